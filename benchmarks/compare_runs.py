"""Compare two run folders of recipes/maniskill_bc.py: every tensor of the saved policy and every per-episode outcome.

    python benchmarks/compare_runs.py RUN_A RUN_B

Prints whether the two policies are bit-identical and whether each task's evaluation episodes came out the same
(how a change that must keep the main job's behaviour is checked).
"""
import json
import sys

import torch

a, b = sys.argv[1], sys.argv[2]
pa = torch.load(f"{a}/checkpoints/playbook_bc.pt", weights_only=True)
pb = torch.load(f"{b}/checkpoints/playbook_bc.pt", weights_only=True)
def tensors(sd, prefix=""):
    for k, v in sd.items():
        if isinstance(v, dict):
            yield from tensors(v, f"{prefix}{k}.")
        elif torch.is_tensor(v):
            yield f"{prefix}{k}", v
ta, tb = dict(tensors({"playbook": pa["playbook"], "play_bc": pa["play_bc"]})), dict(tensors({"playbook": pb["playbook"], "play_bc": pb["play_bc"]}))
assert ta.keys() == tb.keys(), set(ta) ^ set(tb)
same = all(torch.equal(ta[k], tb[k]) for k in ta)
print(f"{len(ta)} tensors, {sum(v.numel() for v in ta.values())} values: bit-identical = {same}")
for task in pa["tasks"]:
    ea, eb = json.load(open(f"{a}/eval/{task}.json")), json.load(open(f"{b}/eval/{task}.json"))
    keys = ("success_once_per_episode", "success_at_end_per_episode", "episode_seeds")
    print(task, "per-episode outcomes identical =", all(ea[k] == eb[k] for k in keys), ea["success_once"], eb["success_once"])
print("play usage identical =", json.load(open(f"{a}/play_usage.json")) == json.load(open(f"{b}/play_usage.json")))
