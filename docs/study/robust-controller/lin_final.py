import sys; sys.path.insert(0,'docs/study/robust-controller')
from lin_scan import *
from fir import notch_fir
F5=notch_fir()
import itertools
def cands():
    return {"C3":dict(h=5000,l=2000,kp=5000,li=8e6,fref=False),"C3 no li":dict(h=5000,l=2000,kp=5000,li=1e-9,fref=False),
            "default(no filt)":dict(h=10000,l=8000,kp=20000,li=0,fref=False,nofilt=True),"paper(no filt)":dict(h=2800,l=4000,kp=10000,li=0,fref=False,nofilt=True)}
ws=np.linspace(50,62800,4000)
for name,p in cands().items():
    fir=None if p.get("nofilt") else F5; hm=() if p.get("nofilt") else HM
    # nominal R (L=2,D=0) margins
    C=ctrl_matrices(p["h"],p["l"],p["kp"],2,0,fir=fir,hm=hm,sub=bool(hm),li=p["li"],fref=p["fref"])
    P=plant_matrices(plant_modes(),2,0)
    gm,pm,ms,wc=margins(loop_resp(*C,*P,ws),ws)
    # delay margin: extra unmodelled output delay samples
    dm=0
    for extra in range(1,6):
        if rho(*C,*plant_matrices(plant_modes(),2,extra))<1: dm=extra
        else: break
    # gain margin by scaling loop gain
    gmax=1.0
    for gg in np.arange(1.05,4.0,0.05):
        if rho(*C,*P,g=gg)<1: gmax=gg
        else: break
    gmin=1.0
    for gg in np.arange(0.95,0.05,-0.05):
        if rho(*C,*P,g=gg)<1: gmin=gg
        else: break
    # worst rho over full linear grid
    w=0;arg=None
    for L,D in itertools.product(range(4),range(3)):
        C2=ctrl_matrices(p["h"],p["l"],p["kp"],L,D,fir=fir,hm=hm,sub=bool(hm),li=p["li"],fref=p["fref"])
        for xi2,r2,wnf,bf in itertools.product((0.005,0.01,0.05),(0.5,1.0,2.0),(0.97,1.03),(0.9,1.1)):
            r=rho(*C2,*plant_matrices(plant_modes(xi2,r2,wnf,bf),L,D))
            if r>w: w=r;arg=(L,D,xi2,r2,wnf,bf)
    print(f"{name:16s} R nominal: rho {rho(*C,*P):.4f} Ms {ms:.2f} gain range x[{gmin:.2f},{gmax:.2f}] extra-delay margin {dm} samples | worst rho over grid {w:.4f} at {arg}",flush=True)
