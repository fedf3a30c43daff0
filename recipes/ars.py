"""ARS (Mania et al. 2018), V2-t: the baseline of the paper's comparison.

Each epoch perturbs the zero-initialised policy along N random directions, evaluates the 2N
policies theta +- nu * delta_k in ONE batched feeder env (common scenarios per +/- pair),
keeps the b best directions by max(r+, r-) and ascends  theta += alpha/(b sigma_R) sum (r+ - r-) delta
(torch.optim.SGD). `--set normalize_states=false` gives ARS-V1 (no state normalisation).
The code is derbench/algos/ars.py; the values come from derbench/configs/<task>.toml, table [ars]:

    oscillation: linear policy, alpha 3e-3, nu 1e-2, N 8
    imbalance:   MLP (16, 16) tanh, alpha 1e-2, nu 3e-2, N 16

Run (writes OUT/config.toml, OUT/metrics.csv, OUT/checkpoint.pt, OUT/policy.pt):

    python recipes/ars.py --task imbalance --out runs/ars_imbalance
    python recipes/ars.py --resume runs/ars_imbalance --epochs 200

Same as `derbench train --algo ars ...`.
"""

import sys

from derbench.algos.config import CONFIG_DIR
from derbench.cli.train import recipe_main

if __name__ == "__main__":
    sys.exit(recipe_main("ars", doc=__doc__, config_dir=CONFIG_DIR))
