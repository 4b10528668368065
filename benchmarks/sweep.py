"""Sweeps of a recipe's config on Ray Tune (see ``torchrl_playbook.benchmarking.sweep``).

    python benchmarks/sweep.py --grid playbook.horizon=5,10 playbook.num-plays=8,32 --seeds 0 1 2 --out results/sweep
"""
from torchrl_playbook.benchmarking.sweep import main

if __name__ == "__main__":
    main()
