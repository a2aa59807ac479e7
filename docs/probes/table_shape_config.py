import numpy as np, torch, sys, json
from ferl.teach.expert import expert_traces
from ferl.features.training import learn_feature, TrainConfig
from ferl.features.evaluation import mse_norm, random_predictions
from ferl.features.ground_truth import ground_truth, canonical_name
from ferl.world.sampling import test_states
from ferl.experiments.features import test_scene
torch.set_num_threads(1)
feats = sys.argv[1].split(","); n_sub = int(sys.argv[2]); variants = {k: json.loads(v) for k, v in (a.split("=", 1) for a in sys.argv[3:])}
kinds = ("paper", "realistic"); out = {}
for f in feats:
    pool = expert_traces(f, 20, seed=0)
    sc = test_scene(f)
    tests = {k: test_states(5000, seed=1, scene=sc, kind=k) for k in kinds}
    truth = {k: ground_truth(canonical_name(f), s) for k, s in tests.items()}
    rand = {k: random_predictions("36d", s, n=5) for k, s in tests.items()}
    rng = np.random.default_rng(0)
    for sub in range(n_sub):
        tr = [pool[i] for i in rng.choice(len(pool), 10, replace=False)]
        for v, kw in variants.items():
            m = learn_feature(tr, f, TrainConfig(**kw), seed=sub)
            for k in kinds:
                out.setdefault((f, k, v), []).append(mse_norm(m.predict(tests[k]), truth[k], rand[k]))
for f in feats:
    for k in kinds:
        print(f, k, " | ".join(f"{v} {np.mean(out[(f,k,v)]):.3f}±{np.std(out[(f,k,v)])/np.sqrt(n_sub):.3f}" for v in variants))
