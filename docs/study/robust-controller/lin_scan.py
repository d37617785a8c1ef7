import sys; sys.path.insert(0,'docs/study/robust-controller')
from lin import *
from fir import notch_fir
from h2 import derived_modes
import itertools
HM=derived_modes()
(w2,_,b2),(w3,_,b3)=HM
def plant_modes(xi2=0.01,r2=1.0,wnf=1.0,bf=1.0):
    # explicit higher modes keep frequency and static ratio relative to mode-1 static (b/wn^2)
    wn=WN*wnf; b=B1*bf
    s1=b/wn**2; s1n=B1/WN**2
    return [(wn,0.01,b),(w2,xi2,b2*r2*s1/s1n),(w3,0.01,b3*s1/s1n)]
def worst(h,l,kp,fir=None,hm=False,full=False,Ls=(0,1,2,3),Ds=(0,1,2)):
    w=0; arg=None
    for L,D in itertools.product(Ls,Ds):
        C=ctrl_matrices(h,l,kp,L,D,fir=fir,hm=HM if hm else (),sub=hm)
        grid=itertools.product((0.005,0.01,0.05),(0.5,1.0,2.0),(0.97,1.0,1.03),(0.9,1.0,1.1)) if full else [(0.01,1.0,1.0,1.0),(0.005,2.0,1.0,1.0),(0.005,0.5,1.0,1.0),(0.05,2.0,1.0,1.0),(0.05,0.5,1,1),(0.005,2.0,0.97,1.1),(0.005,0.5,1.03,0.9)]
        for xi2,r2,wnf,bf in grid:
            P=plant_matrices(plant_modes(xi2,r2,wnf,bf),L,D)
            r=rho(*C,*P)
            if r>w: w=r; arg=(L,D,xi2,r2,wnf,bf)
    return w,arg
if __name__=="__main__":
    F5=notch_fir(); F7=notch_fir(True); F9=notch_fir(True,True)
    for (h,l,kp) in ((10000,8000,20000),(6000,4000,5000),(5000,2000,10000),(4000,3000,5000),(3000,2000,5000)):
        for dn,kw in (("none",{}),("hm",{"hm":True}),("fir5",{"fir":F5}),("fir7",{"fir":F7}),("hm fir5",{"hm":True,"fir":F5})):
            C=ctrl_matrices(h,l,kp,2,0,fir=kw.get("fir"),hm=HM if kw.get("hm") else (),sub=kw.get("hm",False))
            P=plant_matrices(plant_modes(),2,0)
            print(h,l,kp,f"{dn:8s} nominal R rho {rho(*C,*P):.4f}  worst(sub-grid) %.4f %s"%worst(h,l,kp,**kw),flush=True)
