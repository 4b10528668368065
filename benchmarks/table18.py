"""Table 18 of the paper on our data (see ``torchrl_playbook.benchmarking.table18``).

    python benchmarks/table18.py                 # PushCube-v1 + LiftPegUpright-v1, 3 seeds, 100 episodes each
    python benchmarks/table18.py --quick         # a few minutes: 1 seed, short training, 10 episodes
"""
from torchrl_playbook.benchmarking.table18 import main

if __name__ == "__main__":
    main()
