"""Adam-ARS: the paper's Algorithm 2 (ARS-V2-t with the gradient estimate fed to Adam).

Each epoch perturbs the zero-initialised policy along N random directions, evaluates the 2N
policies theta +- nu * delta_k in ONE batched feeder env (the + and - policy of a direction
see the same scenario), keeps the b best directions, and takes an Adam step (lr alpha,
betas 0.9/0.999, eps 1e-8) along  g = 1/(b sigma_R) sum (r+ - r-) delta.  States are
normalised by the running mean/std of every state seen so far. The code is
derbench/algos/ars.py; the values come from derbench/configs/<task>.toml, table [adam-ars]:

    oscillation: linear policy, alpha 3e-3, nu 1e-2, N 8
    imbalance:   MLP (16, 16) tanh, alpha 5e-2, nu 3e-2, N 16

Run (writes OUT/config.toml, OUT/metrics.csv, OUT/checkpoint.pt, OUT/policy.pt):

    python recipes/adam_ars.py --task oscillation --out runs/adam_ars_oscillation
    python recipes/adam_ars.py --task imbalance --seed 3 --out runs/adam_ars_imb_s3 --set eval_every=10
    python recipes/adam_ars.py --resume runs/adam_ars_oscillation --epochs 150

Same as `derbench train --algo adam-ars ...`.
"""

import sys

from derbench.algos.config import CONFIG_DIR
from derbench.cli.train import recipe_main

if __name__ == "__main__":
    sys.exit(recipe_main("adam-ars", doc=__doc__, config_dir=CONFIG_DIR))
