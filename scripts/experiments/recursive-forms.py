#!/usr/bin/env python3
"""The recursive path's two step forms, alone and averaged, on the swimmer (docs/ACCURACY.md,
"Tried and not kept"): a numpy model of `--linear 2 --recursive 2000` (levels: the last two
observations and actions; differences: the newest observation, the difference, the actions),
each one-step map fitted by ridge on D random Fourier features plus a linear part, rolled out
over k = 10 with the forecast fed back (clamped to the training range); M maps of each form
with their own frequencies, their one-step predictions averaged at every step of the rollout.
Prints validation h = 1, 5, 10 and test h = 1, 2, 3, 5, 8, 10 for the levels alone, the
differences alone and both. Needs numpy.

  M=2 python3 scripts/experiments/recursive-forms.py ../shared/data/swimmer_blind1.0.csv 5 \
      0-19 ../shared/data/swimmer_blind0.8.csv 15-24 20-24 0.1 0.01 0

(arguments: training CSV, d_o, training ids, test CSV, test ids, validation ids, λ of the
levels form, λ of the differences form, seed; M and BWS, the bandwidth's factor, from the
environment.)
"""
import numpy as np, sys, os
name,do,tr_ids,te_file,te_ids,val_ids=sys.argv[1:7]
L=2; D=int(os.environ.get("D","2000")); lamL=float(sys.argv[7]); lamD=float(sys.argv[8]); seed=int(sys.argv[9])
do=int(do); K=10
def load(f):
    d=np.loadtxt(f,delimiter=',',skiprows=1)
    return {int(i):d[d[:,0]==i][:,1:] for i in np.unique(d[:,0])}
def ids(s):
    a,b=s.split('-');return range(int(a),int(b)+1)
tr=load(name); te=load(te_file)
train=[tr[i] for i in ids(tr_ids)]; test=[te[i] for i in ids(te_ids)]; val=[tr[i] for i in ids(val_ids)]
allo=np.concatenate([T[:,:do] for T in train]);lo,hi=allo.min(0),allo.max(0)
def windows(trajs,start):
    Os=[];As=[]
    for T in trajs:
        o,a=T[:,:do],T[:,do:]
        for i in range(start,len(o)-K+1):
            Os.append(o[i-L:i+K]);As.append(a[i-L:i+K])
    return np.array(Os),np.array(As)
def regs_lev(O,A,t):
    return np.concatenate([O[:,t-L:t].reshape(len(O),-1), A[:,t-L+1:t+1].reshape(len(O),-1)],1)
def regs_dif(O,A,t):
    d=O[:,t-L+1:t]-O[:,t-L:t-1]
    return np.concatenate([O[:,t-1], d.reshape(len(O),-1), A[:,t-L+1:t+1].reshape(len(O),-1)],1)
class Model:
    def __init__(s,rng,regs,lam):
        s.regs=regs; s.lam=lam
        Xa=[];Ya=[]
        for T in train:
            o,a=T[:,:do],T[:,do:]
            for t in range(L,len(o)):
                Xa.append(regs(o[None],a[None],t)[0]);Ya.append(o[t]-o[t-1])
        X0=np.array(Xa);Y0=np.array(Ya)
        s.ys=Y0.std(0)+1e-12; s.mu=X0.mean(0); s.sd=X0.std(0)+1e-12
        z=(X0-s.mu)/s.sd
        idx=rng.integers(0,len(z),(2000,2)); dist=np.sqrt(((z[idx[:,0]]-z[idx[:,1]])**2).sum(1)); bw=np.median(dist[dist>0])*float(os.environ.get("BWS","1"))
        s.W=rng.normal(size=(X0.shape[1],D))/bw
        F=s.feat(X0); s.th=np.linalg.solve(F.T@F+lam*np.eye(F.shape[1]),F.T@(Y0/s.ys))
    def feat(s,x):
        z=(x-s.mu)/s.sd
        u=z@s.W; return np.concatenate([np.cos(u)/np.sqrt(D), np.sin(u)/np.sqrt(D), z, np.ones((len(z),1))],1)
    def step(s,P,A,t): return (s.feat(s.regs(P,A,t))@s.th)*s.ys
def ens_rollout(ms,w,O,A):
    P=O.copy()
    for h in range(K):
        t=L+h
        p=sum(wi*m.step(P,A,t) for m,wi in zip(ms,w))+P[:,t-1]
        P[:,t]=np.clip(p,lo,hi)
    return P
def score(ms,w,O,A):
    P=ens_rollout(ms,w,O,A)
    e=((P[:,L:]-O[:,L:])**2).sum(2).mean(0)
    return e
Ote,Ate=windows(test,10); Ova,Ava=windows(val,10)
rng=np.random.default_rng(seed)
M=int(os.environ.get("M","2")); ms=[Model(rng,regs_lev,lamL) for _ in range(M)]+[Model(rng,regs_dif,lamD) for _ in range(M)]
for name,w in [("levels",tuple([1/M]*M+[0]*M)),("differences",tuple([0]*M+[1/M]*M)),("both",tuple([0.5/M]*(2*M)))]:
    ev=score(ms,w,Ova,Ava); et=score(ms,w,Ote,Ate)
    print(name,'val',' '.join('%.4f'%x for x in ev[[0,4,9]]),'test',' '.join('%.4f'%x for x in et[[0,1,2,4,7,9]]),flush=True)
