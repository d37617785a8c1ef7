"""Grid robustness of a candidate design: never lost? worst peak error and where."""
import sys, itertools, time, json
sys.path.insert(0,'docs/study/robust-controller')
import h2
from h2 import *
from fir import notch_fir
from rtctl.physics.mismatch import Mismatch
F5=list(notch_fir())
CANDS={
 "C1": ({"observer_gain_rad_s":5000.,"lambda_rad_s":2000.,"boundary_layer_mm_s":7.5}, {"hm":True,"fir":F5,"rf":2,"oe":10e-3,"li":8e6,"ff":1}),
 "C3": ({"observer_gain_rad_s":5000.,"lambda_rad_s":2000.,"boundary_layer_mm_s":15.0}, {"hm":True,"fir":F5,"rf":2,"oe":10e-3,"li":8e6,"ff":1}),
 "C4": ({"observer_gain_rad_s":5000.,"lambda_rad_s":2000.,"boundary_layer_mm_s":15.0}, {"fir":F5,"rf":2,"oe":10e-3,"li":8e6}),
 "P+": ({"observer_gain_rad_s":2800.,"lambda_rad_s":4000.,"boundary_layer_mm_s":7.5}, {"hm":True,"fir":F5,"rf":2,"oe":10e-3,"li":8e6,"ff":1}),
 "C2": ({"observer_gain_rad_s":8000.,"lambda_rad_s":3000.,"boundary_layer_mm_s":7.5}, {"hm":True,"fir":F5,"rf":2,"oe":10e-3,"li":9e6,"ff":1,"fref":1}),
}
def main(name, part, nparts, sec=0.12):
    g,d=CANDS[name]
    LD=[(L,D) for L in range(4) for D in range(3)]
    HMV=[(a,b) for a in (0.005,0.01,0.05) for b in (0.5,1.0,2.0)]
    corners=list(itertools.product((-1,1),repeat=5))
    jobs=list(itertools.product(LD,HMV,corners))[part::nparts]
    worst=(0,None); lost=[]; t0=time.time()
    for (L,D),(xi2,r2),c in jobs:
        mm=Mismatch(k1=0.3*c[0],k2=0.3*c[1],mu1=0.3*c[2],wn=0.03*c[3],mpi=0.1*c[4])
        P=plant_cfg(3,L,xi2=xi2,r2=r2,mism=mm)
        r=run(g,d,P,delay=D,dist=True,seconds=sec)
        m=max(r)
        if m==float('inf'): lost.append(((L,D),(xi2,r2),c,r))
        if m>worst[0]: worst=(m,((L,D),(xi2,r2),c,[round(x,2) for x in r]))
    print(json.dumps({"cand":name,"part":part,"n":len(jobs),"lost":len(lost),"lost_ex":str(lost[:5]),"worst":str(worst),"s":time.time()-t0}),flush=True)
if __name__=="__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]) if len(sys.argv)>4 else 0.12)
