"""Best harness: the chosen design C3 and comparisons. Run: cd /work/main && .venv/bin/python docs/study/robust-controller/final.py"""
import sys; sys.path.insert(0,'docs/study/robust-controller')
import h2
from h2 import *
from fir import notch_fir
F5=list(notch_fir())
SEC=0.3
DESIGN={"hm":True,"fir":F5,"rf":2,"oe":10e-3,"li":8e6,"ff":1}          # full design (plant has higher modes)
DESIGN_1M={"fir":F5,"rf":2,"oe":10e-3,"li":8e6}                           # same without higher-mode model
C3={"observer_gain_rad_s":5000.,"lambda_rad_s":2000.,"boundary_layer_mm_s":15.0}
R=plant_cfg(3,2); RM=plant_cfg(3,2,mism=DECLARED); S1=plant_cfg(1,0)
def row(tag,g,d,d1=None):
    a=run(g,d,RM,dist=True,seconds=SEC); b=run(g,d,R,seconds=SEC); c=run(g,d1 if d1 is not None else d,S1,seconds=SEC)
    print(f"{tag:34s} (a) {fmt(a)} | (b) {fmt(b)} | (c) {fmt(c)}",flush=True)
if __name__=="__main__":
    print("taps",np.round(F5,6))
    print("targets (a)                           5.6    4.3    1.8    3.1    4.9")
    row("C3 full design",C3,DESIGN,DESIGN_1M)
    row("C3 without OE adaptation",C3,dict(DESIGN,oe=0),dict(DESIGN_1M,oe=0))
    row("C3 without integral term",C3,dict(DESIGN,li=0),dict(DESIGN_1M,li=0))
    row("C3 without droop cancel (rf=0)",C3,dict(DESIGN,rf=0),dict(DESIGN_1M,rf=0))
    row("C3 without hm model",C3,dict(DESIGN,hm=False),DESIGN_1M)
    row("C3 without FIR",C3,{k:v for k,v in DESIGN.items() if k not in("fir","rf")},{k:v for k,v in DESIGN_1M.items() if k not in("fir","rf")})
    row("C3 gains, bare rtctl tick",C3,{},{})
    row("paper gains + design",PAPER,DESIGN,DESIGN_1M)
    row("paper gains, bare",PAPER,{},{})
    row("default gains + design",DEFAULT,DESIGN,DESIGN_1M)
    row("default gains, bare",DEFAULT,{},{})
