"""Linearised sampled closed loop (about x=0, no reference, no adaptation): closed-loop spectral
radius and loop-gain margins at the plant input. Mirrors k2.cl2's controller exactly (linear drift)."""
import sys; sys.path.insert(0,'docs/study/robust-controller')
import numpy as np
from rtctl.physics.simenv import expm
DT=5e-5; NH=40
WN=2637.0; MU=2*0.01*WN; B1=9.280767009248693
def ctrl_matrices(h, lam, kp, Lc, D, fir=None, hm=(), sub=False, wn2=WN**2, mu=MU, b=B1, li=0.0, fref=False):
    fir = np.array([1.0]) if fir is None else np.asarray(fir)
    NF=len(fir); G=(NF-1)//2 if NF>1 else 0; A=Lc+G
    nz=2*len(hm)
    # state: [w, y1, y2] + yh(NH) + uh(NH) + zs(nz) + zh(NH)
    iw,iy1,iy2=0,1,2; iyh=3; iuh=iyh+NH; izs=iuh+NH; izh=izs+nz; iie=izh+NH; n=iie+1
    hmm=[]
    for (w,xi,bj) in hm:
        M=np.zeros((3,3)); M[0,1]=1; M[1,0]=-w*w; M[1,1]=-2*xi*w; M[1,2]=bj
        P=expm(M*DT); hmm.append((P[:2,:2],P[:2,2]))
    acc=lambda x,v,u: -mu*v-wn2*x+b*u
    def rk4(x,v,u,hh):
        a1=acc(x,v,u); x2=x+.5*hh*v; v2=v+.5*hh*a1; a2=acc(x2,v2,u); x3=x+.5*hh*v2; v3=v+.5*hh*a2
        a3=acc(x3,v3,u); x4=x+hh*v3; v4=v+hh*a3; a4=acc(x4,v4,u)
        return x+hh/6*(v+2*v2+2*v3+v4), v+hh/6*(a1+2*a2+2*a3+a4)
    def step(s,y):
        s=s.copy(); uh=s[iuh:iuh+NH].copy()
        va=uh[D]; zt=0.0
        for j,(P,g) in enumerate(hmm):
            z=s[izs+2*j:izs+2*j+2]; z=P@z+g*va; s[izs+2*j:izs+2*j+2]=z; zt+=z[0]
        zh=s[izh:izh+NH].copy(); s[izh+1:izh+NH]=zh[:-1]; s[izh]=zt
        yc=y-s[izh+Lc] if sub else y
        yh=s[iyh:iyh+NH].copy(); s[iyh+1:iyh+NH]=yh[:-1]; s[iyh]=yc
        yf=float(np.dot(fir,s[iyh:iyh+NF])) if NF>1 else yc
        # observer RK4 (rtctl observer_step with linear drift)
        y1=s[iy1]; y_half=0.125*(3*yf+6*y1-s[iy2]); w=s[iw]; u0=uh[A+D]
        wd=lambda w_,yy: -h*(w_+h*yy)+(-mu*(w_+h*yy)-wn2*yy)+b*u0
        k1=wd(w,y1); k2=wd(w+.5*DT*k1,y_half); k3=wd(w+.5*DT*k2,y_half); k4=wd(w+DT*k3,yf)
        w=w+DT/6*(k1+2*k2+2*k3+k4); vh=w+h*yf
        s[iw]=w; s[iy2]=y1; s[iy1]=yf
        xp,vp=yf,vh
        for age in range(A+D,0,-1): xp,vp=rk4(xp,vp,uh[age-1],DT)
        e=xp; ed=vp
        s[iie]=s[iie]+DT*e
        ss=ed+lam*e+li*s[iie]
        u=((0.0 if fref else mu*vp+wn2*xp)-lam*ed-li*e-kp*ss)/b
        s[iuh+1:iuh+NH]=uh[:-1]; s[iuh]=u
        return s,u
    Ac=np.zeros((n,n)); Bc=np.zeros(n); Cc=np.zeros(n)
    z=np.zeros(n)
    s0,u0=step(z,1.0); Bc=s0; Dc=u0
    for i in range(n):
        e=np.zeros(n); e[i]=1.0; si,ui=step(e,0.0); Ac[:,i]=si; Cc[i]=ui
    return Ac,Bc,Cc,Dc
def plant_matrices(modes, L, D, wn2=WN**2, mu=MU, b=B1):
    """modes: list of (w, xi, b) incl. mode 1 first. state: modal (x,v)s + tip history (L) + u queue (D)."""
    nm=len(modes); n=2*nm+L+D
    Ap=np.zeros((n,n)); Bp=np.zeros(n); Cp=np.zeros(n)
    for j,(w,xi,bj) in enumerate(modes):
        M=np.zeros((3,3)); M[0,1]=1; M[1,0]=-w*w; M[1,1]=-2*xi*w; M[1,2]=bj
        P=expm(M*DT)
        Ap[2*j:2*j+2,2*j:2*j+2]=P[:2,:2]
        if D==0: Bp[2*j:2*j+2]=P[:2,2]
        else: Ap[2*j:2*j+2,2*nm+L+D-1]=P[:2,2]   # oldest queued u acts
    it=2*nm
    # tip history: h0 = tip_k (current, before update) ... we store tip_{k-1..k-L}
    # y_k = tip_{k-L}: if L==0, y = tip_k = sum x_j
    if L==0:
        for j in range(nm): Cp[2*j]=1.0
    else:
        for j in range(nm): Ap[it,2*j]=1.0  # next h[0] = tip_k
        for i in range(1,L): Ap[it+i,it+i-1]=1.0
        Cp[it+L-1]=1.0
    iq=2*nm+L
    if D>0:
        Bp[iq]=1.0  # newest
        for i in range(1,D): Ap[iq+i,iq+i-1]=1.0
    return Ap,Bp,Cp
def closed(Ac,Bc,Cc,Dc,Ap,Bp,Cp,g=1.0):
    # y=Cp xp; u=g*(Cc xc + Dc y); xc'=Ac xc + Bc y; xp'=Ap xp + Bp u
    nc=len(Bc); npl=len(Bp)
    T=np.zeros((nc+npl,nc+npl))
    T[:nc,:nc]=Ac; T[:nc,nc:]=np.outer(Bc,Cp)
    T[nc:,:nc]=g*np.outer(Bp,Cc); T[nc:,nc:]=Ap+g*Dc*np.outer(Bp,Cp)
    return T
def rho(*a,**k):
    return float(np.max(np.abs(np.linalg.eigvals(closed(*a,**k)))))
def loop_resp(Ac,Bc,Cc,Dc,Ap,Bp,Cp,ws):
    """L(e^jw) = -C(z)P(z) (negative feedback convention) at plant input."""
    out=[]
    for w in ws:
        z=np.exp(1j*w*DT)
        C=Cc@np.linalg.solve(z*np.eye(len(Bc))-Ac,Bc)+Dc
        P=Cp@np.linalg.solve(z*np.eye(len(Bp))-Ap,Bp)
        out.append(-C*P)
    return np.array(out)
def margins(Lw, ws):
    """gain margin (dB), phase margin (deg) at the unity crossings, peak sensitivity."""
    S=1/(1+Lw); ms=np.max(np.abs(S))
    ph=np.angle(Lw); mag=np.abs(Lw)
    gm=np.inf; pm=np.inf; wc=[]
    for i in range(len(ws)-1):
        # phase crossing -180: Im L changes sign with Re<0
        if np.sign(Lw[i].imag)!=np.sign(Lw[i+1].imag) and Lw[i].real<0:
            gm=min(gm,-20*np.log10(abs(Lw[i].real)))
        if (mag[i]-1)*(mag[i+1]-1)<0:
            pm=min(pm,180-abs(np.degrees(ph[i]))); wc.append(ws[i])
    return gm,pm,ms,wc
