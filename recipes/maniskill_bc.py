"""Playbook+BC on ManiSkill3 (Appendix K): train a playbook on demonstrations, convert them into state-play
data, train play BC per task and evaluate in ManiSkill on the CPU.

    python recipes/maniskill_bc.py                      # shipped PushCube-v1 + LiftPegUpright-v1 data
    python recipes/maniskill_bc.py --preset paper       # Table 18 settings (3e5 steps; long)
    python recipes/maniskill_bc.py --playbook.steps 2000 --eval.episodes 20 --logger.backend wandb
"""
import argparse
import logging
import sys

import tyro

from torchrl_playbook.experiment import PRESETS, PlaybookBCConfig, apply_preset, run_playbook_bc


def main(argv=None):
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default="default", choices=sorted(PRESETS))
    known, rest = pre.parse_known_args(argv)
    cfg = tyro.cli(PlaybookBCConfig, default=apply_preset(PlaybookBCConfig(), known.preset), args=rest,
                   description=__doc__)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    out = run_playbook_bc(cfg)
    print(f"\nPlaybook+BC, run folder {out['run_dir']}\n")
    print(out["table"])
    t = out["timings"]
    print(f"\nwall time: total {t['total_s']:.0f} s (playbook {t['playbook_s']:.0f} s, play BC {t['play_bc_s']:.0f} s, "
          f"evaluation {t['eval_s']:.0f} s)")


if __name__ == "__main__":
    main(sys.argv[1:])
