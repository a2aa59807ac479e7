import numpy as np, torch, sys, time
from ferl.teach.expert import expert_traces
from ferl.features.training import learn_feature, TrainConfig
from ferl.features.traces import FeatureTrace
from ferl.features.evaluation import mse_norm, random_predictions
from ferl.features.ground_truth import ground_truth, canonical_name
from ferl.world.sampling import test_states
from ferl.experiments.features import test_scene
from ferl.state import EE_POSITION
torch.set_num_threads(1)
def respace(t, key):
    if key == "ee":
        x = t.states[:, EE_POSITION]
    else:  # the whole arm: every link position (the 27d part)
        x = t.states[:, 61+9:61+36]
    d = np.r_[0, np.cumsum(np.linalg.norm(np.diff(x, axis=0), axis=1))]
    marks = np.linspace(0, d[-1], len(t))
    idx = np.unique(np.abs(d[None, :] - marks[:, None]).argmin(1))
    return FeatureTrace(t.states[idx], v0=t.v0, vn=t.vn, feature=t.feature, name=t.name)
feats = sys.argv[1].split(","); variants = ("none", "ee", "arm"); kinds = ("paper", "realistic"); out = {}
for f in feats:
    pool = expert_traces(f, 20, seed=0)
    sc = test_scene(f)
    tests = {k: test_states(5000, seed=1, scene=sc, kind=k) for k in kinds}
    truth = {k: ground_truth(canonical_name(f), s) for k, s in tests.items()}
    rand = {k: random_predictions("36d", s, n=5) for k, s in tests.items()}
    rng = np.random.default_rng(0)
    for sub in range(int(sys.argv[2]) if len(sys.argv) > 2 else 3):
        tr = [pool[i] for i in rng.choice(len(pool), 10, replace=False)]
        for v in variants:
            use = tr if v == "none" else [respace(t, v) for t in tr]
            m = learn_feature(use, f, TrainConfig(), seed=sub)
            for k in kinds:
                out.setdefault((f, k, v), []).append(mse_norm(m.predict(tests[k]), truth[k], rand[k]))
            out.setdefault((f, "n", v), []).append(np.mean([len(t) for t in use]))
for f in feats:
    for k in kinds:
        print(f, k, " | ".join(f"{v} {np.mean(out[(f,k,v)]):.3f}±{np.std(out[(f,k,v)])/np.sqrt(len(out[(f,k,v)])):.3f}" for v in variants))
    print(f, "states/trace", {v: round(np.mean(out[(f,'n',v)]),1) for v in variants})
