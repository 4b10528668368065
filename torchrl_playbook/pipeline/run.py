"""The run folder every recipe writes into, and the timing of its stages.

A run lives in one folder: ``config.json``, ``checkpoints/``, ``buffers/`` (on-disk replay buffers),
``metrics/`` (the TorchRL logger's output), ``eval/`` (per-task results and videos), ``timings.json`` and
``results.md``. Started again with the same folder, a run resumes every stage; started with another config,
it stops before any work and names the flags that differ (``--force`` resumes anyway: what the changes make
stale is removed and recomputed, and the new config is recorded).
"""
from __future__ import annotations

import importlib.util
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Optional

import torch
from torchrl.record.loggers import Logger, get_logger

from torchrl_playbook.checks import flag_name
from torchrl_playbook.config import LoggerConfig, RunConfig, resolve_files, to_dict
from torchrl_playbook.io import compare_config, flatten, read_json, write_json, write_text
from torchrl_playbook.training import seed_everything

logger = logging.getLogger(__name__)

NOT_RESULTS = ("run.run_dir", "run.force", "run.progress", "run.compile", "logger", "selectors", "scenarios.workers")
"""Config fields a run folder may resume under changed, at any depth of the recorded config: how a run is shown or
stored, which selectors a planning run evaluates (it changes no stage of another), how many processes evaluate
the scenarios (at the same threads the outcomes do not depend on it), and ``run.compile``, a speed switch.
Compiling changes the playbook's losses by float rounding (tested within tolerance), so a run resumed with it
flipped is no longer bit-exact. Threads are compared: they regroup the float sums of every stage."""


@dataclass
class Run:
    """An open run folder: where stages write, the logger they log to, and how long each took."""

    dir: Path
    logger: Optional[Logger] = None
    progress: bool = True
    compile: bool = False
    """torch.compile the playbook loss's NLL term (``RunConfig.compile``)"""
    timings: dict = field(default_factory=dict)
    """this process's wall time per stage"""
    earlier_timings: dict = field(default_factory=dict)
    """what the folder's ``timings.json`` held when this process opened it (earlier processes' totals)"""
    config_record: Optional[dict] = None
    """the config to record in ``config.json`` by :meth:`record_config` (None: recorded already)"""

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time a stage: its wall time lands in ``timings[f"{name}_s"]``, and in ``timings.json`` once the config
        is recorded (a run refused before that, for its data say, leaves no times to count as one more process)."""
        logger.info("stage %s", name)
        start = time.time()
        yield
        self.timings[f"{name}_s"] = self.timings.get(f"{name}_s", 0.0) + time.time() - start
        if self.config_record is None:
            self._save_timings()

    def record_config(self) -> None:
        """Record the run's config, once its data has loaded (so that a run refused for its data, a mistyped
        path say, can be started again in the same folder with the mistake mended)."""
        if self.config_record is not None:
            write_json(self.config_record, self.dir / "config.json", indent=1)
            self.config_record = None
            if self.timings:
                self._save_timings()

    def log(self, key: str, value: float, step: int = 0) -> None:
        if self.logger is not None:
            self.logger.log_scalar(key, value, step=step)

    @property
    def total_timings(self) -> dict:
        """Wall time per stage summed over every process that ran in this folder (a resumed run's training counts
        its earlier sittings; a stage cut short by a kill is not counted), and ``processes``, how many ran."""
        earlier = {k: v for k, v in self.earlier_timings.items() if k not in ("processes", "this_process")}
        total = {k: earlier.get(k, 0.0) + self.timings.get(k, 0.0) for k in {*earlier, *self.timings}}
        return dict(total, processes=int(self.earlier_timings.get("processes", 0)) + 1)

    def _save_timings(self) -> None:
        write_json(dict(self.total_timings, this_process=self.timings), self.dir / "timings.json", indent=1)

    def write_timings(self, total_s: float) -> None:
        """Record this process's whole wall time (``timings.json`` holds the folder's totals, :attr:`total_timings`,
        and this process's own under ``this_process``)."""
        self.timings["total_s"] = total_s
        self._save_timings()


def wall_time(total: dict, parts: Optional[dict] = None) -> str:
    """``wall time: total 489 s (playbook 410 s, ...)`` from :attr:`Run.total_timings`; ``parts`` maps stage keys
    to the names shown (default: every stage); a folder several processes ran in says how many."""
    parts = parts if parts is not None else {k: k[:-2] for k in total if k.endswith("_s") and k != "total_s"}
    shown = ", ".join(f"{name} {total[k]:.0f} s" for k, name in parts.items() if k in total)
    runs = total.get("processes", 1)
    return (f"wall time: total {total.get('total_s', 0.0):.0f} s" + (f" ({shown})" if shown else "")
            + (f", summed over the {runs} runs in this folder" if runs > 1 else ""))


def make_logger(cfg: LoggerConfig, run_dir: Path, exp_name: str) -> Logger:
    needs = {"wandb": "wandb", "tensorboard": "tensorboard"}.get(cfg.backend)
    if needs and importlib.util.find_spec(needs) is None:
        raise ImportError(f"--logger.backend {cfg.backend} needs the {needs!r} package: pip install -e '.[{needs}]'")
    kwargs = {}
    if cfg.backend == "wandb":
        # one wandb run per run folder: a resumed run logs on into the run it started (wandb resumes by id)
        id_file = run_dir / "metrics" / "wandb_id"
        if not id_file.exists():
            import uuid

            id_file.parent.mkdir(parents=True, exist_ok=True)
            write_text(uuid.uuid4().hex[:16], id_file)
        kwargs["wandb_kwargs"] = dict(mode=cfg.wandb_mode, project=cfg.project, dir=str(run_dir),
                                      id=id_file.read_text().strip())
    return get_logger(cfg.backend, logger_name=str(run_dir / "metrics"), experiment_name=exp_name, **kwargs)


def remove_matching(run_dir: Path, patterns) -> list[Path]:
    """Delete what each glob pattern matches in ``run_dir`` (files and folders); returns the paths removed. The
    ``--force`` rules of every recipe (what a changed config makes stale) end here."""
    import shutil

    removed = []
    for pattern in patterns:
        for path in Path(run_dir).glob(pattern):
            shutil.rmtree(path) if path.is_dir() else path.unlink()
            removed.append(path)
    return removed


RECORDED_BEFORE = {"beam.roots": 1, "tt.plan.roots": 1}
"""Fields added to the code with a default that changes what a run computes, and the value a run folder recorded
without them ran with (matched at any depth: ``plan.beam.roots`` too). Such a folder then differs from the new
default, so its results are not taken for the new behaviour's."""


def _defaults(config) -> Optional[dict]:
    """Every field's default of a recipe's config dataclass (None for a dict, or one that needs arguments), as a
    record lacking the field is read: :data:`RECORDED_BEFORE` where it names the field."""
    if isinstance(config, dict):
        return None
    try:
        defaults = to_dict(type(config)())
    except TypeError:
        return None

    def implied(d: dict, prefix: str = "") -> None:
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                implied(v, key + ".")
            else:
                for field, value in RECORDED_BEFORE.items():
                    if key == field or key.endswith("." + field):
                        d[k] = value
    implied(defaults)
    return defaults


def open_run(config, name: str, seed: int, run: RunConfig, logger_cfg: Optional[LoggerConfig] = None, *,
             on_force: Optional[Callable[[Path, list[str], dict, dict], None]] = None,
             defaults: Optional[dict] = None, ignore: tuple[str, ...] = (),
             hint: str = "start a new --run-dir, or pass --force to resume under the new config") -> Run:
    """Create or resume the run folder of ``config`` (a recipe's whole config, a dataclass or a dict); then set
    torch's threads, seed every RNG and open the logger.

    A folder that holds work done under another config is refused (:class:`ConfigMismatchError` naming the flags
    that differ and ``hint``) unless ``run.force``; then ``on_force(run_dir, changed, old, new)`` (the changed
    dotted fields, the recorded and the new config flattened) removes what the changes make stale. The config is recorded by :meth:`Run.record_config`.
    ``defaults``: how a record lacking a field is read (default: a config dataclass's own defaults). ``ignore``:
    dotted fields not compared (as :data:`NOT_RESULTS`), such as those a record made before it was trimmed holds.
    """
    if run.threads:
        torch.set_num_threads(run.threads)
    run_dir = Path(run.run_dir or f"runs/{name}__{seed}__{time.strftime('%Y%m%d-%H%M%S')}")
    record = config if isinstance(config, dict) else to_dict(config)
    compared = compare_config(run_dir / "config.json", record, ignore=(*NOT_RESULTS, *ignore), force=run.force, hint=hint,
                              name_of=lambda field: flag_name(config, field),
                              defaults=defaults if defaults is not None else _defaults(config),
                              canonical=same_files)
    pending = record
    if compared is not None:
        changed, recorded = compared
        if not changed:
            pending = None
        else:  # only with --force
            logger.warning("%s: resuming under a changed config (%s)", run_dir, ", ".join(changed))
            if on_force is not None:
                on_force(run_dir, changed, flatten(recorded), flatten(record))
    run_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(seed)
    log = make_logger(logger_cfg, run_dir, name) if logger_cfg is not None else None
    timings = run_dir / "timings.json"
    earlier = read_json(timings, "delete it (only the wall times are lost)") if timings.exists() else {}
    if earlier and "processes" not in earlier:  # written before the sums: one process's times
        earlier = dict(earlier, processes=1)
    return Run(dir=run_dir, logger=log, progress=run.progress, compile=run.compile, config_record=pending,
               earlier_timings=earlier)


FILE_FIELDS = ("files", "extra_files")
"""Config fields (last dotted part) that list data files: compared as the files they name, so a folder recorded with
relative paths resumes under the same files given absolute (how Ray Tune's trials get them), and the reverse."""


def same_files(field: str, value):
    """``value`` in the form run folders compare it: a :data:`FILE_FIELDS` list as its resolved paths."""
    if field.rsplit(".", 1)[-1] in FILE_FIELDS and isinstance(value, (list, tuple)):
        return [str(p.resolve()) for p in resolve_files(value)]
    return value


PRINT_CONFIG_PREFIX = "config: "
"""what starts the line ``--print-config`` prints"""


def run_recipe(config_type, presets: Optional[dict], main: Callable, description: str,
               describe: Callable[[dict], str]) -> None:
    """A recipe's command line: read its config (``--preset`` and flags), run ``main(config)`` with logging set
    up, print ``describe(result)``. Bad input (a run folder of another config, a missing or unreadable data file)
    ends with one line naming it and exit status 2, before any long work. With ``--print-config``, only print the
    config the flags give, as JSON (``{"config": ..., "defaults": ...}``, the record a run folder's
    ``config.json`` holds and the defaults an older record is read with), and exit: how ``benchmarks/sweep.py``
    checks that a finished trial's command still means its config."""
    import json
    import sys

    from torchrl_playbook.config import cli
    from torchrl_playbook.data import TrajectoryFileError
    from torchrl_playbook.io import ConfigMismatchError, UnreadableFileError

    argv = sys.argv[1:]
    config = cli(config_type, presets, argv=[a for a in argv if a != "--print-config"], description=description)
    if "--print-config" in argv:
        record = to_dict(config)
        flags = {field: flag_name(config, field) for field in flatten(record)}
        print(PRINT_CONFIG_PREFIX + json.dumps(dict(config=record, defaults=_defaults(config), flags=flags)))
        return
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("mani_skill").setLevel(logging.ERROR)
    try:
        out = main(config)
    except (ConfigMismatchError, TrajectoryFileError, UnreadableFileError) as e:
        sys.exit(print(f"error: {e}", file=sys.stderr) or 2)
    print(describe(out))
