#!/usr/bin/env python3
"""The recursive path's step, joint or control-affine in the actions (docs/ACCURACY.md,
"A control-affine step"): a numpy model of `--linear 2 --recursive D` in the differences form
(the newest observation and the difference of the last two, the actions a_{t-1} and a_t),
fitted by ridge regression (its dual form) on random Fourier features plus a linear part and
rolled out over k = 10 with the forecast fed back (clamped to the training range), without the
PSCM's residual. MODE=joint: the features read the observations and the actions together (the
build before). MODE=affine: they read the observations alone, and the row holds each feature
and its products with every action, so the step is affine in the actions. Prints validation
h = 1, 5, 10, the validation mean over horizons and test h = 1, 2, 3, 5, 8, 10 for each λ of
LAMS. Needs numpy.

  D=1000 MODE=affine LAMS=0.1,0.3,1 python3 scripts/experiments/recursive-affine.py \
      ../shared/data/swimmer_blind1.0.csv 5 0-19 ../shared/data/swimmer_blind0.8.csv 15-24 20-24 0

(arguments: training CSV, d_o, training ids, test CSV, test ids, validation ids, seed.)
"""
import numpy as np, sys, os
name, do, tr_ids, te_file, te_ids, val_ids = sys.argv[1:7]
seed = int(sys.argv[7])
L = 2; D = int(os.environ.get("D", "1000")); do = int(do); K = 10
MODE = os.environ.get("MODE", "affine")
def load(f):
    d = np.loadtxt(f, delimiter=',', skiprows=1)
    return {int(i): d[d[:, 0] == i][:, 1:] for i in np.unique(d[:, 0])}
def ids(s):
    a, b = s.split('-'); return range(int(a), int(b) + 1)
tr = load(name); te = load(te_file)
train = [tr[i] for i in ids(tr_ids)]; test = [te[i] for i in ids(te_ids)]; val = [tr[i] for i in ids(val_ids)]
allo = np.concatenate([T[:, :do] for T in train]); lo, hi = allo.min(0), allo.max(0)
def windows(trajs, start):
    Os = []; As = []
    for T in trajs:
        o, a = T[:, :do], T[:, do:]
        for i in range(start, len(o) - K + 1):
            Os.append(o[i - L:i + K]); As.append(a[i - L:i + K])
    return np.array(Os), np.array(As)
def parts(O, A, t):
    """State part (o_{t-1}, o_{t-1} - o_{t-2}) and actions (a_{t-1}, a_t) of step t."""
    d = O[:, t - L + 1:t] - O[:, t - L:t - 1]
    s = np.concatenate([O[:, t - 1], d.reshape(len(O), -1)], 1)
    return s, A[:, t - L + 1:t + 1].reshape(len(O), -1)
class Model:
    def __init__(s, rng, lam):
        S = []; Aa = []; Ya = []
        for T in train:
            o, a = T[:, :do], T[:, do:]
            for t in range(L, len(o)):
                ss, aa = parts(o[None], a[None], t); S.append(ss[0]); Aa.append(aa[0]); Ya.append(o[t] - o[t - 1])
        S = np.array(S); Aa = np.array(Aa); Y0 = np.array(Ya)
        s.ys = Y0.std(0) + 1e-12; s.mu = S.mean(0); s.sd = S.std(0) + 1e-12
        s.amu = Aa.mean(0); s.asd = Aa.std(0) + 1e-12
        X = np.concatenate([(S - s.mu) / s.sd, (Aa - s.amu) / s.asd], 1) if MODE == "joint" else (S - s.mu) / s.sd
        idx = rng.integers(0, len(X), (2000, 2))
        dist = np.sqrt(((X[idx[:, 0]] - X[idx[:, 1]]) ** 2).sum(1)); bw = np.median(dist[dist > 0])
        s.W = rng.normal(size=(X.shape[1], D)) / bw
        F = s.feat(S, Aa); s.th = F.T @ np.linalg.solve(F @ F.T + lam * np.eye(F.shape[0]), Y0 / s.ys)
    def feat(s, S, Aa):
        z = (S - s.mu) / s.sd; za = (Aa - s.amu) / s.asd
        if MODE == "joint":
            u = np.concatenate([z, za], 1) @ s.W
            phi = np.concatenate([np.cos(u), np.sin(u)], 1) / np.sqrt(D)
            return np.concatenate([phi, z, za, np.ones((len(z), 1))], 1)
        u = z @ s.W; phi = np.concatenate([np.cos(u), np.sin(u)], 1) / np.sqrt(D)
        blocks = [phi] + [phi * za[:, [i]] for i in range(za.shape[1])]
        return np.concatenate(blocks + [z, za, np.ones((len(z), 1))], 1)
    def step(s, P, A, t):
        ss, aa = parts(P, A, t); return (s.feat(ss, aa) @ s.th) * s.ys
def score(m, O, A):
    P = O.copy()
    for h in range(K):
        t = L + h; P[:, t] = np.clip(m.step(P, A, t) + P[:, t - 1], lo, hi)
    return ((P[:, L:] - O[:, L:]) ** 2).sum(2).mean(0)
Ote, Ate = windows(test, 10); Ova, Ava = windows(val, 10)
for lam in [float(x) for x in os.environ.get("LAMS", "0.1").split(",")]:
    m = Model(np.random.default_rng(seed), lam); ev = score(m, Ova, Ava); et = score(m, Ote, Ate)
    print(MODE, 'D', D, 'lam', lam, 'val', ' '.join('%.4f' % x for x in ev[[0, 4, 9]]), 'valmean %.4f' % ev.mean(),
          'test', ' '.join('%.4f' % x for x in et[[0, 1, 2, 4, 7, 9]]), flush=True)
