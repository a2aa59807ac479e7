import numpy as np, torch, sys, time
from ferl.teach.expert import expert_traces
from ferl.features.training import learn_feature, TrainConfig
from ferl.features.evaluation import mse_norm, random_predictions
from ferl.features.ground_truth import ground_truth, canonical_name
from ferl.world.sampling import test_states
from ferl.experiments.features import test_scene
torch.set_num_threads(1)
feats = sys.argv[1].split(","); paces = sys.argv[2].split(","); space = sys.argv[3] if len(sys.argv) > 3 else "cv"
kinds = ("paper", "realistic"); out = {}
for f in feats:
    pool = expert_traces(f, 20 if f not in ("between_objects","test_laptop_location") else 40, seed=0)
    sc = test_scene(f)
    tests = {k: test_states(5000, seed=1, scene=sc, kind=k) for k in kinds}
    truth = {k: ground_truth(canonical_name(f), s) for k, s in tests.items()}
    rand = {k: random_predictions("36d", s, n=5) for k, s in tests.items()}
    rng = np.random.default_rng(0)
    for sub in range(3):
        tr = [pool[i] for i in rng.choice(len(pool), 10, replace=False)]
        for pc in paces:
            t0 = time.time()
            m = learn_feature(tr, f, TrainConfig(pace=pc, space=space), seed=sub)
            for k in kinds:
                out.setdefault((f, k, pc), []).append(mse_norm(m.predict(tests[k]), truth[k], rand[k]))
            out.setdefault((f, "space", pc), []).append(m.space)
            out.setdefault((f, "sec", pc), []).append(time.time() - t0)
for f in feats:
    for k in kinds:
        print(f, k, " | ".join(f"{pc} {np.mean(out[(f,k,pc)]):.3f}±{np.std(out[(f,k,pc)])/np.sqrt(len(out[(f,k,pc)])):.3f}" for pc in paces))
    print(f, "spaces", {pc: out[(f,'space',pc)] for pc in paces}, "sec", {pc: round(np.mean(out[(f,'sec',pc)]),1) for pc in paces})
