"""`edgs bench SUITE`: run a paper suite (or the quick / full preset) and write the report."""
from __future__ import annotations

import argparse
import shlex
import sys
from contextlib import contextmanager
from pathlib import Path

from edgs.errors import EdgsError


def add_parser(subparsers) -> None:
    from edgs.bench.suites import BUDGETS, PRESETS, SUITES

    p = subparsers.add_parser(
        "bench", help="reproduce the paper's comparisons at CPU budgets",
        description="Run a benchmark suite; results are resumable JSON files, the report is markdown + PNG plots. "
                    f"Suites: {', '.join(SUITES)}; presets: {', '.join(PRESETS)} (quick: the main comparison on "
                    "lego and fern, ~15 min on 2 CPU cores; full: every suite at 2000 steps, ~3 h; `--list` "
                    "estimates it from earlier runs).")
    p.add_argument("suite", help=f"one of {', '.join(list(PRESETS) + list(SUITES))}")
    p.add_argument("--scenes", nargs="+", default=None,
                   help="comma/space separated: lego, fern, dtu_scan24 (../shared/scenes), generated, or paths "
                        "(default: the preset's, else lego,fern)")
    p.add_argument("--configs", default=None, help="comma separated configuration names (default: all of the suite)")
    p.add_argument("--budget", choices=sorted(BUDGETS), default=None, help="default: the preset's, else quick")
    p.add_argument("--steps", type=int, default=None, help="override the budget's step count (default: the budget's)")
    p.add_argument("--out", default="runs/bench", help="result files and run folders (default runs/bench)")
    p.add_argument("--report", default="docs/paper_results.md", help="markdown report to (re)write")
    p.add_argument("--figures", default=None, help="PNG folder (default: <report dir>/figures)")
    p.add_argument("--generated", default="24,96,72,0", help="generated scene: n_views,width,height,seed")
    p.add_argument("--device", default="auto", help="training device (auto, cpu, cuda)")
    p.add_argument("--force", action="store_true", help="recompute finished configurations")
    p.add_argument("--stale", action="store_true",
                   help="recompute finished configurations whose results came from other code (see the report)")
    p.add_argument("--report-only", action="store_true", help="only regenerate the report from existing results")
    p.add_argument("--list", action="store_true", help="print the jobs and exit")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--workers", type=int, default=0,
                   help="run the suite's runs on a local Dask cluster of N worker processes, N runs at a time "
                        "(same result files; needs pip install 'edgs[cluster]')")
    p.add_argument("--cluster", default="", metavar="ADDRESS",
                   help="run them on an existing Dask scheduler instead, e.g. tcp://host:8786 (workers with "
                        "--nthreads 1 and the scenes and --out at the same paths; docs/scaling.md)")
    p.add_argument("--run-threads", type=int, default=0,
                   help="torch threads of each run on the cluster (default: this process's, as in a serial bench, "
                        "which gives its results to the last digit; other counts change the last digits)")
    p.set_defaults(func=run)


def plan(args) -> tuple[list, list, object, str]:
    """(suites, scene specs, budget, command) for parsed args."""
    from edgs.bench import scenes as scene_mod
    from edgs.bench.suites import BUDGETS, PRESETS, get_suite, select_configs

    preset = PRESETS.get(args.suite)
    names = list(preset["suites"]) if preset else [args.suite]
    suites = [get_suite(n) for n in names]
    chosen = [c for c in (args.configs or "").split(",") if c]
    if chosen:
        if len(suites) != 1:
            raise EdgsError("--configs needs a single suite, not a preset")
        suites = [select_configs(suites[0], chosen)]
    elif preset:
        suites = [select_configs(s, preset["configs"].get(s.name)) for s in suites]
    budget_name = args.budget or (preset["budget"] if preset else "quick")
    budget = BUDGETS[budget_name].with_steps(args.steps)
    default_scenes = preset["scenes"] if preset else PRESETS["quick"]["scenes"]
    scene_args = scene_mod.parse_scene_list(args.scenes) or list(default_scenes)
    try:
        generated = tuple(int(v) for v in args.generated.split(","))
        assert len(generated) == 4
    except (ValueError, AssertionError):
        raise EdgsError(f"--generated: expected n_views,width,height,seed, got {args.generated!r}") from None
    specs, missing = [], []
    for name in scene_args:
        try:
            specs.append(scene_mod.resolve_scene(name, generated=generated))
        except EdgsError as exc:
            missing.append(str(exc))
    for m in missing:
        print(f"edgs bench: skipping scene: {m}", file=sys.stderr)
    if not specs:
        raise EdgsError("no usable scene: " + "; ".join(missing))
    cmd = ["edgs", "bench", args.suite, "--scenes", ",".join(scene_args), "--budget", budget_name]
    if args.steps:
        cmd += ["--steps", str(args.steps)]
    if args.configs:
        cmd += ["--configs", args.configs]
    if args.generated != "24,96,72,0":
        cmd += ["--generated", args.generated]
    cmd += ["--out", args.out, "--report", args.report]
    return suites, specs, budget, shlex.join(cmd)


def run(args) -> int:
    from edgs.bench.report import write_report
    from edgs.bench.runner import Job, ResultStore, run_suite
    from edgs.bench.scenes import materialize

    suites, specs, budget, command = plan(args)
    store = ResultStore(args.out)
    if args.list:
        from edgs.bench.runner import estimate_seconds
        from edgs.bench.suites import PRESETS

        only = (PRESETS.get(args.suite) or {}).get("suite_scenes", {})
        jobs = []
        for s in suites:
            for spec in specs:
                if s.name in only and spec.name not in only[s.name]:
                    continue
                for c in s.configs:
                    job = Job(s.name, spec, c, budget, Path(args.out) / "runs" / s.name / spec.name / c.name)
                    jobs.append(job)
                    recipe = {k: v for k, v in job.recipe().items() if v not in (0, 0.0, 1, False) or k == "init"}
                    print(f"{s.name}/{spec.name}/{c.name}\t{budget.steps} steps\t{recipe}")
        from edgs.bench.trainer_runner import TrainerRunner

        capabilities = TrainerRunner(device=args.device, progress=False).capabilities()
        total, unknown = estimate_seconds(jobs, store, capabilities)
        for need, (ok, reason) in sorted(capabilities.items()):
            count = sum(1 for j in jobs if j.config.requires == need)
            if count and not ok:
                print(f"{count} jobs will be skipped: {reason}")
        unique = len({(j.scene.name, j.fingerprint()) for j in jobs})
        print(f"{len(jobs)} jobs, {unique} distinct runs; estimated {total / 60:.0f} min on this machine "
              f"from earlier runs in {args.out}"
              + (f" ({unknown} runs without a measurement of their scene)" if unknown else ""))
        return 0
    if not args.report_only:
        from edgs.bench.suites import PRESETS
        from edgs.bench.trainer_runner import TrainerRunner

        on_cluster = bool(args.workers or args.cluster)
        if on_cluster:  # the workers write run folders and read scenes: absolute paths
            store = ResultStore(Path(args.out).resolve())
        specs = [materialize(s, store.root / "scenes") for s in specs]
        runner = TrainerRunner(device=args.device, progress=not args.no_progress and not on_cluster)
        only = (PRESETS.get(args.suite) or {}).get("suite_scenes", {})
        with suite_runs(args) as make_runs:
            for s in suites:
                suite_specs = [x for x in specs if x.name in only[s.name]] if s.name in only else specs
                summary = run_suite(s, suite_specs, budget, store, runner, command=command,
                                    progress=not args.no_progress, force=args.force, stale=args.stale,
                                    runs=make_runs())
                print(f"edgs bench {s.name}: ran {summary.ran}, kept {summary.kept}, reused {summary.reused}, "
                      f"skipped {summary.skipped}, failed {summary.failed}")
    figures = Path(args.figures) if args.figures else Path(args.report).parent / "figures"
    from edgs.bench.suites import SUITES

    # the report covers every suite with results for these scenes, in the paper's order
    report_suites = [s for s in SUITES.values() if store.records(s.name, [x.name for x in specs])]
    ran = {s.name: s for s in suites}
    report_suites = [ran.get(s.name, s) for s in report_suites]
    path = write_report(args.report, report_suites, store, [x.name for x in specs], figures, command)
    print(f"edgs bench: report {path}")
    return 0


@contextmanager
def suite_runs(args):
    """A maker of each suite's `runs` for run_suite: SerialRuns, or DaskRuns on the cluster of --workers N /
    --cluster ADDRESS (opened here, closed on exit)."""
    from edgs.bench.runner import SerialRuns

    if not (args.workers or args.cluster):
        yield SerialRuns
        return
    from edgs.bench.distributed import DaskRuns
    from edgs.cluster import dask_client, describe

    with dask_client(args.workers, args.cluster) as client:
        where, threads = describe(client, args.cluster), DaskRuns(client, threads=args.run_threads).threads
        print(f"edgs bench: runs on {where['workers']} Dask workers at {where['scheduler']}, {where['threads']} at a "
              f"time, {threads} torch threads each")
        yield lambda: DaskRuns(client, threads=args.run_threads)


def main(argv: list[str] | None = None) -> int:  # python -m edgs.bench.commands
    parser = argparse.ArgumentParser(prog="edgs")
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bench", *(argv if argv is not None else sys.argv[1:])])
    return int(args.func(args) or 0)
