"""Jobs, the resumable result store, and the loop that runs a suite.

One result file per (suite, scene, configuration): `<out>/<suite>/<scene>/<config>.json`.
A finished configuration is never recomputed: a file with status "ok" and the same
fingerprint (recipe + scene protocol + budget) is kept as is, and an identical recipe that
finished in another suite (the 3DGS baseline appears in several) is copied instead of
retrained. Failed and skipped configurations are retried on the next run.

The runner is injected: any callable `runner(job) -> dict` (see `RunOutput`) with an
optional `capabilities()` -> {name: (available, reason)}; `edgs.bench.trainer_runner`
provides the real one, tests use fakes. Where the runs happen is injected too: `SerialRuns`
(here, one after another) or edgs.bench.distributed.DaskRuns (the tasks of a Dask cluster); the
result files are written by `run_suite` in this process either way, each once its run has finished.
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import platform
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from edgs.bench.scenes import SceneSpec
from edgs.bench.suites import BenchConfig, Budget, Suite, fingerprint
from edgs.io.files import json_default, write_text

SCHEMA_VERSION = 1
# bump when the meaning of a result changes, so that old files are recomputed
HARNESS_VERSION = 2


# harness-level EDGS init options and their defaults (edgs.init.config.InitConfig's)
def _edgs_option_defaults() -> dict:
    """The harness's EDGS options at InitConfig's defaults (what a recipe without them runs with)."""
    from edgs.init.config import InitConfig

    d = InitConfig()
    return {"confidence_filter": d.use_confidence_filter, "reprojection_filter": d.use_reprojection_filter,
            "sh_init": d.fit_sh, "sampling": d.sampling, "matcher": "default"}


EDGS_OPTION_DEFAULTS = _edgs_option_defaults()


@dataclass
class Job:
    """One (suite, scene, configuration) to run at a budget, in `run_dir`."""

    suite: str
    scene: SceneSpec
    config: BenchConfig
    budget: Budget
    run_dir: Path

    def recipe(self) -> dict:
        """The resolved recipe: everything that determines the result (no names or labels)."""
        c, b = self.config, self.budget
        opts = dict(c.init_options)
        init = self.scene.baseline_init if c.init == "baseline" else c.init
        recipe = {
            "init": init,
            "strategy": c.strategy,
            "noise_means": c.noise_means,
            "noise_colors": c.noise_colors,
            "duplicate": c.duplicate,
            "duplicate_sigma": c.duplicate_sigma,
            "train_views": c.train_views,
            "track_motion": c.track_motion,
        }
        if init == "edgs":
            # options equal to the defaults are dropped so that equal recipes share one result
            opts = {k: v for k, v in opts.items() if k not in EDGS_OPTION_DEFAULTS or EDGS_OPTION_DEFAULTS[k] != v}
            recipe["edgs"] = {
                "num_refs": int(opts.pop("num_refs", max(1, round(b.num_refs * c.refs_scale)))),
                "matches_per_ref": int(opts.pop("matches_per_ref", max(1, round(b.matches_per_ref * c.matches_scale)))),
                "neighbours": int(opts.pop("neighbours", b.neighbours)),
                **opts,
            }
        if init == "random":
            recipe["random_points"] = int(round(b.random_points * self.scene.random_points_scale))
        return recipe

    def fingerprint(self) -> str:
        scene = {k: v for k, v in self.scene.as_dict().items() if k != "note"}
        if scene.get("generated"):
            scene["path"] = ""  # a generated scene is defined by its parameters
        budget = {k: v for k, v in dataclasses.asdict(self.budget).items() if k != "name"}  # presets share runs
        return fingerprint({"recipe": self.recipe(), "scene": scene, "budget": budget,
                            "harness": HARNESS_VERSION})


# What a runner returns (a plain dict):
#   metrics: {"psnr", "ssim", "lpips" (or None), "lpips_reason" (when None)}
#   num_gaussians, num_init_gaussians (optional), steps
#   seconds: {"init", "train", "total"}  (total includes init)
#   curve: [{"step", "seconds" (wall incl. init), "loss", "psnr", "ssim", "num_gaussians"}]
#   motion: MotionTracker.result() or None;  notes: [str]
RunOutput = dict
Runner = Callable[[Job], RunOutput]


class ResultStore:
    """Result files under `root` (atomic writes, one JSON per job)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def path(self, suite: str, scene: str, config: str) -> Path:
        return self.root / suite / scene / f"{config}.json"

    def load(self, suite: str, scene: str, config: str) -> dict | None:
        return _read_json(self.path(suite, scene, config))

    def save(self, record: dict) -> Path:
        path = self.path(record["suite"], record["scene"], record["config"])
        return write_text(path, json.dumps(record, indent=1, default=json_default))

    def find_ok(self, scene: str, fp: str, code: str | None = None) -> dict | None:
        """A finished result with this fingerprint in any suite (made by `code`, if given)."""
        for path in sorted(self.root.glob(f"*/{scene}/*.json")):
            record = _read_json(path)
            if record and record.get("status") == "ok" and record.get("fingerprint") == fp \
                    and (code is None or record.get("code_version") == code):
                return record
        return None

    def records(self, suite: str, scenes: list[str] | None = None) -> list[dict]:
        out = []
        for path in sorted((self.root / suite).glob("*/*.json")):
            record = _read_json(path)
            if record and (scenes is None or record.get("scene") in scenes):
                out.append(record)
        return out


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


_CODE_VERSION: str | None = None


def code_version() -> str:
    """A short hash of the package sources outside edgs/bench (what produced a result).

    Results are not invalidated by it (a finished configuration stays finished); the report
    flags suites whose results come from different code, and `--stale` recomputes those."""
    global _CODE_VERSION
    if _CODE_VERSION is None:
        import hashlib

        root = Path(__file__).resolve().parents[1]
        digest = hashlib.sha256()
        for path in sorted(root.rglob("*.py")):
            rel = path.relative_to(root)
            if rel.parts[0] == "bench" or "__pycache__" in rel.parts:
                continue
            digest.update(str(rel).encode() + b"\0" + path.read_bytes() + b"\0")
        _CODE_VERSION = digest.hexdigest()[:12]
    return _CODE_VERSION


def git_commit() -> str | None:
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parents[2],
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def machine_info() -> dict:
    """The machine a result was measured on (shown in the report)."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "system": f"{platform.system()} {platform.release()}"}
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except Exception:  # torch missing or broken: the report says so
        info["torch"] = None
    return info


@dataclass
class SuiteRunSummary:
    ran: int = 0
    kept: int = 0      # finished before, not recomputed
    reused: int = 0    # same recipe finished in another suite, copied
    skipped: int = 0   # a requirement is missing (reason recorded)
    failed: int = 0


def run_suite(suite: Suite, scenes: list[SceneSpec], budget: Budget, store: ResultStore,
              runner: Runner, runs_root: str | Path | None = None, command: str = "",
              progress: bool = True, force: bool = False, stale: bool = False, runs=None) -> SuiteRunSummary:
    """Run every configuration of `suite` on every scene (resumable, see the module docstring).

    force: recompute everything; stale: also recompute results made by other code
    (`code_version`), and do not copy such results from other suites. runs: where the runs happen,
    `SerialRuns()` (the default: here, one after another) or edgs.bench.distributed.DaskRuns (on a
    cluster, several at once). Either way every result file is written here, once its run has finished,
    so a run that died is never recorded; a job whose recipe is running already waits for that run and
    copies its result, as it would after it in a serial run."""
    from tqdm import tqdm

    runs_root = Path(runs_root) if runs_root else store.root / "runs"
    runs = runs if runs is not None else SerialRuns()
    summary = SuiteRunSummary()
    capabilities = runner.capabilities() if hasattr(runner, "capabilities") else {}
    jobs = [Job(suite.name, scene, config, budget, runs_root / suite.name / scene.name / config.name)
            for scene in scenes for config in suite.configs]
    bar = tqdm(total=len(jobs), desc=f"bench {suite.name}", unit="run", disable=not progress)
    running: dict[str, dict] = {}  # fingerprint -> base record of the job that runs that recipe
    waiting: dict[str, list[Job]] = {}  # fingerprint -> later jobs with that recipe

    def settle(job: Job) -> None:
        """Keep, copy, skip, queue behind a running recipe, or submit `job`."""
        fp = job.fingerprint()
        existing = store.load(suite.name, job.scene.name, job.config.name)
        current = not stale or (existing or {}).get("code_version") == code_version()
        if not force and existing and existing.get("status") == "ok" and existing.get("fingerprint") == fp and current:
            summary.kept += 1
            return bar.update()
        if fp in running:
            return waiting.setdefault(fp, []).append(job)
        base = _base_record(job, fp, command)
        other = None if force else store.find_ok(job.scene.name, fp, code_version() if stale else None)
        if other is not None:
            store.save(_reused_record(other, base))
            summary.reused += 1
            return bar.update()
        need = job.config.requires
        if need and not capabilities.get(need, (False, f"runner does not provide '{need}'"))[0]:
            reason = capabilities.get(need, (False, f"runner does not provide '{need}'"))[1]
            store.save({**base, "status": "skipped", "reason": reason})
            summary.skipped += 1
            return bar.update()
        running[fp] = base
        runs.submit(runner, job)

    for job in jobs:
        settle(job)
    for job, outcome in runs.completed():
        fp = job.fingerprint()
        store.save({**running.pop(fp), **outcome})
        if outcome["status"] == "ok":
            summary.ran += 1
        elif outcome["status"] == "skipped":
            summary.skipped += 1
        else:
            summary.failed += 1
            tqdm.write(f"bench {suite.name}: {job.scene.name}/{job.config.name} failed: {outcome['reason']}")
        bar.set_postfix_str(f"{job.scene.name}/{job.config.name}")
        bar.update()
        for later in waiting.pop(fp, []):
            settle(later)
    bar.close()
    return summary


def _reused_record(other: dict, base: dict) -> dict:
    """The record of a job whose recipe finished elsewhere (`other`): its results, with where, when and by
    which code they were made."""
    record = {**other, **base, "status": "ok", "reused_from": f"{other['suite']}/{other['config']}"}
    for key in ("created", "elapsed", "run_dir", "machine", "command", "code_version", "git_commit"):
        record[key] = other.get(key)
    return record


def attempt(runner: Runner, job: Job) -> dict:
    """One run of `job`: what its record adds to the base record (wherever it ran): "created" (when the run
    started) and {**output, "status": "ok", "elapsed"}, {"status": "skipped", "reason"} when the runner
    skips it, or {"status": "failed", "reason", "traceback", "elapsed"} when it raises (one broken
    configuration must not stop the suite)."""
    created, start = _now(), time.perf_counter()
    try:
        output = runner(job)
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        return {"created": created, "status": "failed", "reason": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(), "elapsed": time.perf_counter() - start}
    if output.get("skipped"):
        return {"created": created, "status": "skipped", "reason": output["skipped"]}
    return {"created": created, **output, "status": "ok", "elapsed": time.perf_counter() - start}


class SerialRuns:
    """run_suite's runs in this process, one after another in the order they were submitted (a run
    submitted while `completed` is being read is run after the others)."""

    def __init__(self) -> None:
        self.queue: list[tuple[Runner, Job]] = []

    def submit(self, runner: Runner, job: Job) -> None:
        self.queue.append((runner, job))

    def completed(self):
        """(job, attempt outcome) of each submitted run, as it finishes."""
        while self.queue:
            runner, job = self.queue.pop(0)
            yield job, attempt(runner, job)


def _sweep_x(job: Job):
    """The x value of a sweep point: config.x, or the recipe entry named by config.x_from."""
    if not job.config.x_from:
        return job.config.x
    value = job.recipe()
    for key in job.config.x_from.split("."):
        value = value.get(key) if isinstance(value, dict) else None
    return value if value is not None else job.config.x


def _base_record(job: Job, fp: str, command: str) -> dict:
    return {
        "schema": SCHEMA_VERSION,
        "suite": job.suite,
        "scene": job.scene.name,
        "config": job.config.name,
        "label": job.config.label,
        "x": _sweep_x(job),
        "group": job.config.group,
        "fingerprint": fp,
        "recipe": job.recipe(),
        "budget": dataclasses.asdict(job.budget),
        "scene_spec": job.scene.as_dict(),
        "run_dir": str(job.run_dir),
        "machine": machine_info(),
        "command": command,
        "code_version": code_version(),
        "git_commit": git_commit(),
        "created": _now(),
    }


def _now() -> str:
    """The UTC time, to the second (ISO 8601)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def estimate_seconds(jobs: list[Job], store: ResultStore,
                     capabilities: dict | None = None) -> tuple[float, int]:
    """Predicted wall time of `jobs` from finished results in `store`: 0 for a job already
    finished or one that will be skipped (its `requires` is False in `capabilities`); else, per
    scene, the median of init + (train seconds per step) x steps + the evaluation overhead over
    earlier runs of that scene; a recipe shared by several suites counts once. Returns
    (seconds, runs without data)."""
    import statistics

    per_scene: dict[str, list[tuple[float, float, float]]] = {}
    for path in store.root.glob("*/*/*.json"):
        r = _read_json(path)
        if not r or r.get("status") != "ok" or r.get("reused_from") or not r.get("steps"):
            continue
        sec = r.get("seconds") or {}
        overhead = max(0.0, (r.get("elapsed") or 0.0) - sec.get("total", 0.0))
        per_scene.setdefault(r["scene"], []).append(
            (sec.get("init", 0.0), sec.get("train", 0.0) / r["steps"], overhead))
    total, unknown, seen = 0.0, 0, set()
    for job in jobs:
        fp = job.fingerprint()
        if fp in seen or store.find_ok(job.scene.name, fp) is not None:
            continue  # the same recipe runs once (or has finished already)
        need = job.config.requires
        if need and capabilities is not None and not capabilities.get(need, (False, ""))[0]:
            continue  # will be skipped at once
        seen.add(fp)
        samples = per_scene.get(job.scene.name)
        if not samples:
            unknown += 1
            continue
        init = statistics.median(s[0] for s in samples)
        step = statistics.median(s[1] for s in samples)
        overhead = statistics.median(s[2] for s in samples)
        total += init + step * job.budget.steps + overhead
    return total, unknown
