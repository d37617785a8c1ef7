import numpy as np
def design(N, zeros=(), dzeros=(), flat=0):
    """Type-I FIR length N: A(w)=a0+2 sum a_k cos(k w). A(0)=1; A''(0)=..=0 (flat conditions); A(z)=0; A'(dz)=0.
    Extra DOF solved by min-norm."""
    M = (N-1)//2
    rows=[]; rhs=[]
    k = np.arange(M+1); c = np.where(k==0,1.0,2.0)
    rows.append(c*1.0); rhs.append(1.0)
    for p in range(1, flat+1):  # derivative 2p at 0: sum c_k (-1)^p k^{2p}
        rows.append(c*(k**(2*p))*(-1)**p); rhs.append(0.0)
    for w in zeros:
        rows.append(c*np.cos(k*w)); rhs.append(0.0)
    for w in dzeros:
        rows.append(-c*k*np.sin(k*w)); rhs.append(0.0)
    A=np.array(rows); a=np.linalg.lstsq(A,np.array(rhs),rcond=None)[0]
    taps = np.concatenate([a[:0:-1], a])
    return taps
def resp(taps, w):
    n=np.arange(len(taps)); G=(len(taps)-1)/2
    return np.array([np.sum(taps*np.exp(-1j*wi*(n-G))) for wi in np.atleast_1d(w)]).real
if __name__=="__main__":
    dt=5e-5; w2=16525.8*dt; w3=46272.7*dt
    for N,z,dz,fl in ((5,(w2,w3),(),0),(7,(w2,w3),(),1),(9,(w2,w3),(w2,),1),(9,(w2,w3),(),2),(11,(w2,w3),(w2,),2)):
        t=design(N,z,dz,fl)
        print(N,fl,len(dz), np.round(t,4), "A(2500,2800,8000,12000,16526*0.95,1.05)", np.round(resp(t,np.array([2500,2800,8000,12000,16526*.95,16526*1.05,40000])*dt),4))

def ls_design(N, pass_hi, stop_lo, wp=100.0, zeros=(), dt=5e-5):
    """Constrained weighted LS type-I FIR: A(0)=1, A(zeros)=0, min wp*|A-1|^2 on [0,pass_hi] + |A|^2 on [stop_lo, pi]."""
    M=(N-1)//2; k=np.arange(M+1); c=np.where(k==0,1.0,2.0)
    wpass=np.linspace(0,pass_hi*dt,60); wstop=np.linspace(stop_lo*dt,np.pi,200)
    Cp=c*np.cos(np.outer(wpass,k)); Cs=c*np.cos(np.outer(wstop,k))
    Q=wp*Cp.T@Cp+Cs.T@Cs; q=wp*Cp.T@np.ones(len(wpass))
    E=[c*1.0]+[c*np.cos(k*w*dt) for w in zeros]; f=[1.0]+[0.0]*len(zeros)
    E=np.array(E); f=np.array(f)
    KKT=np.block([[2*Q,E.T],[E,np.zeros((len(f),len(f)))]])
    sol=np.linalg.solve(KKT,np.concatenate([2*q,f]))
    a=sol[:M+1]
    return np.concatenate([a[:0:-1],a])

W2 = 16525.79690934992; W3 = 46272.70986751107
def notch_fir(double2=False, double3=False, dt=5e-5):
    """Product of unit-circle zero pairs at the derived mode-2/3 frequencies, DC gain 1."""
    t = np.array([1.0])
    for w, dbl in ((W2, double2), (W3, double3)):
        q = np.array([1.0, -2*np.cos(w*dt), 1.0])
        t = np.convolve(t, q)
        if dbl: t = np.convolve(t, q)
    return t / t.sum()
