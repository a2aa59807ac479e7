import time, numpy as np, torch
from ferl.experiments.features import real_pool, default_dataset_dir, sim_pool
from ferl.features.training import learn_feature, TrainConfig
torch.set_num_threads(1)
for f in ("laptop", "coffee", "proxemics"):
    p = real_pool(f, default_dataset_dir())[:10]
    t = {}
    for sp in ("36d", "cv", "36d", "cv"):
        t0 = time.perf_counter(); m = learn_feature(p, f, TrainConfig(space=sp), seed=0); t.setdefault(sp, []).append(time.perf_counter() - t0)
    print(f"real {f}: 36d {min(t['36d']):.2f} s, cv {min(t['cv']):.2f} s (ratio {min(t['cv'])/min(t['36d']):.2f}); cv chose {m.space}")
