import numpy as np, torch, torch.nn.functional as F, sys, time
from ferl.teach.expert import expert_traces
from ferl.features.training import learn_feature, TrainConfig
from ferl.features.evaluation import mse_norm, random_predictions
from ferl.features.ground_truth import ground_truth, canonical_name
from ferl.world.sampling import test_states
from ferl.features.network import LEAKY_SLOPE
from ferl.state import EE_POSITION
from ferl.experiments.features import test_scene
torch.set_num_threads(1)
def zval(m, states):
    x = m.inputs(torch.from_numpy(np.array(states)))
    with torch.no_grad():
        for layer in m.net.layers[:-1]:
            x = F.leaky_relu(layer(x), LEAKY_SLOPE)
        return m.net.layers[-1](x).squeeze(-1).double().numpy()
def pace(trace):
    ee = trace.states[:, EE_POSITION]
    d = np.r_[0, np.cumsum(np.linalg.norm(np.diff(ee, axis=0), axis=1))]
    c = d / d[-1] if d[-1] > 0 else np.linspace(0, 1, len(d))
    return trace.v0 - (trace.v0 - trace.vn) * c
def pav(y):
    # isotonic increasing fit (pool adjacent violators)
    v = list(y.astype(float)); w = [1.0]*len(v); idx=[[i] for i in range(len(v))]
    i = 0
    vals=[]; ws=[]; cnt=[]
    for yi in y:
        vals.append(float(yi)); ws.append(1.0); cnt.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            a, b = vals.pop(), vals.pop(); wa, wb = ws.pop(), ws.pop(); ca, cb = cnt.pop(), cnt.pop()
            vals.append((a*wa + b*wb)/(wa+wb)); ws.append(wa+wb); cnt.append(ca+cb)
    return np.repeat(vals, cnt)
feats = sys.argv[1].split(","); kinds = ("paper", "realistic")
out = {}
for f in feats:
    pool = expert_traces(f, 20 if f not in ("between_objects","test_laptop_location") else 40, seed=0)
    sc = test_scene(f)
    tests = {k: test_states(5000, seed=1, scene=sc, kind=k) for k in kinds}
    truth = {k: ground_truth(canonical_name(f), s) for k, s in tests.items()}
    rand = {k: random_predictions("36d", s, n=5) for k, s in tests.items()}
    rng = np.random.default_rng(0)
    for sub in range(3):
        idx = rng.choice(len(pool), 10, replace=False)
        tr = [pool[i] for i in idx]
        m = learn_feature(tr, f, TrainConfig(), seed=sub)
        Z = np.concatenate([zval(m, x.states) for x in tr]); Y = np.concatenate([pace(x) for x in tr])
        coef = np.linalg.lstsq(np.c_[Z, np.ones_like(Z)], Y, rcond=None)[0]
        o = np.argsort(Z); zs = Z[o]; ys = pav(Y[o])
        for k in kinds:
            z = zval(m, tests[k]); p = m.predict(tests[k])
            iso = np.interp(z, zs, ys)
            iso = np.where(z < zs[0], ys[0] + coef[0]*(z - zs[0]), np.where(z > zs[-1], ys[-1] + coef[0]*(z - zs[-1]), iso))
            r = {"raw": mse_norm(p, truth[k], rand[k]), "z": mse_norm(z, truth[k], rand[k]),
                 "affine": mse_norm(z*coef[0]+coef[1], truth[k], rand[k]), "iso": mse_norm(iso, truth[k], rand[k])}
            for v, x in r.items():
                out.setdefault((f, k, v), []).append(x)
        print(f, sub, m.space, flush=True)
for f in feats:
    for k in kinds:
        print(f, k, " ".join(f"{v} {np.mean(out[(f,k,v)]):.3f}±{np.std(out[(f,k,v)])/np.sqrt(3):.3f}" for v in ("raw","z","affine","iso")))
