"""PPO baseline built from TorchRL's pieces (Collector, GAE, ClipPPOLoss, ProbabilisticActor).

Actor: MLP (16, 16) tanh -> loc, state-independent scale, TanhNormal over the action bounds;
critic: ValueOperator around an MLP (16, 16). Each epoch collects 8 episodes (one per env row),
computes GAE (gamma 0.5, lambda 0.95) and runs `update_epochs` passes of clipped-PPO minibatch
updates (clip 0.1, Adam lr 1e-3). The saved policy is the deterministic tanh(loc).
The code is derbench/algos/ppo.py; the values come from derbench/configs/<task>.toml, table [ppo].

Run (writes OUT/config.toml, OUT/metrics.csv, OUT/checkpoint.pt, OUT/policy.pt):

    python recipes/ppo.py --task imbalance --out runs/ppo_imbalance
    python recipes/ppo.py --task oscillation --out runs/ppo_osc --set update_epochs=4

Same as `derbench train --algo ppo ...`.
"""

import sys

from derbench.algos.config import CONFIG_DIR
from derbench.cli.train import recipe_main

if __name__ == "__main__":
    sys.exit(recipe_main("ppo", doc=__doc__, config_dir=CONFIG_DIR))
