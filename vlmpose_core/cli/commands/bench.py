"""`vlmpose bench`: run the closed loop on a task suite, concurrently, and report success.

``--suite synthetic`` generates an Open6DOR-style suite (``--tasks``, ``--seed``,
``--tracks``, ``--up``) into ``<out>/suite``; ``--suite DIR`` runs a folder of task folders
(a suite written earlier, or Open6DOR V2 task folders with ``task_config_new5.json``).
Re-running with the same ``--out`` skips finished tasks (``--tasks`` may change: task i
of a seed is the same whatever the count). ``--ablations`` adds loop
configurations (``full``, ``no-multiview``, ``no-axes``, ``euler``, ``no-memory``, joined
with ``+`` for combinations, or ``paper`` for the paper's Table 4 set), run on the same tasks.
``--rules reference|corrected`` scores Open6DOR V2 folders with the reference evaluator's rules or
ours (``vlmpose_core/open6dor/evaluate.py``); every task is scored both ways and report.md lists
the tasks whose verdict differs. A run resumes only with the rules it started with.
Outputs: ``results.jsonl``, ``summary.json``, ``report.md``, ``sessions/<config>/<task>/``.
"""

from __future__ import annotations

import argparse

HELP = "run a task suite (synthetic or Open6DOR V2 folders) concurrently; writes results, summary and report"

ABLATION_FIELDS = ("multiview", "axes", "euler", "memory")
"""The LoopConfig switches ``--ablations`` turns, each named by its flag without the dashes."""
PAPER_ABLATIONS = ("full", "no-memory", "euler", "no-axes", "no-multiview")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vlmpose_core.cli.commands.loop_options import add_loop_arguments, add_model_arguments
    from vlmpose_core.cli.values import checked, path_value, whole_number

    parser.add_argument(
        "--suite",
        default="synthetic",
        type=path_value,
        metavar="synthetic|DIR",
        help="'synthetic' (generated) or a folder of task folders (default synthetic)",
    )
    parser.add_argument(
        "--tasks",
        type=whole_number(1),
        default=None,
        metavar="N",
        help="number of tasks (synthetic: generated, default 60; DIR: the first N, default all)",
    )
    parser.add_argument(
        "--seed",
        type=checked(int, _suite_check("check_seed"), what="a whole number"),
        default=0,
        metavar="S",
        help="suite seed (default 0)",
    )
    parser.add_argument(
        "--tracks",
        default="position,rotation,6dof",
        type=checked(lambda text: text.split(","), _suite_check("suite_tracks"), what="a list"),
        metavar="LIST",
        help="comma-separated tracks of the synthetic suite (default position,rotation,6dof)",
    )
    parser.add_argument("--up", default="+z", choices=("+z", "+y"), help="up axis of the synthetic scenes (default +z)")
    add_model_arguments(parser)
    parser.add_argument(
        "--concurrency", type=whole_number(1), default=8, metavar="C", help="tasks run at once (default 8)"
    )
    add_executor_arguments(parser)
    add_loop_arguments(parser)
    parser.add_argument(
        "--ablations",
        default=None,
        metavar="LIST",
        help="extra configurations run on the same tasks, e.g. 'full,no-axes,euler' or 'paper'",
    )
    parser.add_argument(
        "--oracle-target",
        action="store_true",
        help="give the loop the task's target and related objects (skips selection)",
    )
    parser.add_argument(
        "--rules",
        choices=("corrected", "reference"),
        default=None,
        help="Open6DOR scoring rules: corrected (default; ours where the reference evaluator is "
        "ambiguous) or reference (its behaviour, for published tables); synthetic tasks: "
        "corrected; with compare: read both runs under these rules",
    )
    parser.add_argument(
        "--out", type=path_value, metavar="DIR", help="output folder (resumable; required to run a suite)"
    )
    parser.add_argument(
        "compare_runs",
        nargs="*",
        metavar="compare RUN_A RUN_B",
        help="compare two finished runs per track and level (see vlmpose_core/bench/compare.py)",
    )


def _suite_check(name: str):
    """The suite's own check ``vlmpose_core.bench.suite.<name>`` (imported when the option is parsed)."""

    def check(value):
        from vlmpose_core.bench import suite

        return getattr(suite, name)(value)

    return check


def _config_name(flags: dict) -> str:
    words = [w for w in _ablation_words() if flags.get(w)]
    return "+".join(words) if words else "full"


def _parse_config(name: str) -> dict:
    from vlmpose_core.errors import VlmposeError

    name = name.strip().lower()
    if name in ("full", "default"):
        return {}
    flags = {}
    for word in name.split("+"):
        if word not in _ablation_words():
            raise VlmposeError(
                f"unknown ablation '{word}'; use full, {', '.join(_ablation_words())} (joined with +) or paper"
            )
        flags[word] = True
    return flags


def _ablation_words() -> dict[str, str]:
    """Ablation word (``no-multiview``: the switch's flag without the dashes) -> the LoopConfig switch."""
    from vlmpose_core.cli.fields import flag_of

    return {flag_of(name).removeprefix("--"): name for name in ABLATION_FIELDS}


def _ablation_field(word: str) -> str:
    return _ablation_words()[word]


def _loop_config(args, flags: dict):
    """The loop settings of ``args``, each ablation of ``flags`` (word -> on) switched from its default."""
    from vlmpose_core.cli.commands.loop_options import loop_config_of
    from vlmpose_core.engine.config import default_of

    switches = {name: default_of(name) for name in ABLATION_FIELDS}  # each set by the name (base flags in it)
    switches.update({_ablation_field(w): not default_of(_ablation_field(w)) for w, on in flags.items() if on})
    return loop_config_of(args, **switches)


def prewarm_physical_check() -> None:
    """Import the physical check's open3d on a side thread (synthetic tasks need it): it takes a
    second or more, which the first episodes spend waiting for their model; inside the first check it
    would hold up every episode of the process."""
    import threading

    def load() -> None:
        try:
            from vlmpose_core.bench.physical import import_backend

            import_backend()
        except Exception:  # the check reports a missing open3d itself
            pass

    threading.Thread(target=load, name="open3d-import", daemon=True).start()


def _check_model(model: str, options: dict) -> None:
    """Make the agent once, as `vlmpose run` does, so a bad model name, --api-key-env or option
    is one line before any task starts (not one error row per task)."""
    from vlmpose_core.agents.registry import make_agent

    agent = make_agent(model, **options)
    close = getattr(agent, "close", None)
    if callable(close):
        close()


def _written_suite(suite_dir, n: int, *, seed: int, tracks, up: str):
    """Task folders of a suite already written with these arguments (generation is deterministic), else None."""
    import json

    try:
        meta = json.loads((suite_dir / "suite.json").read_text())
    except (OSError, ValueError):
        return None
    if (meta.get("seed"), meta.get("tracks"), meta.get("up")) != (seed, list(tracks), up) or len(
        meta.get("tasks", [])
    ) != n:
        return None
    dirs = [suite_dir / "tasks" / t for t in meta["tasks"]]
    if not all((d / "task.json").is_file() and (d / "scene.glb").is_file() for d in dirs):
        return None
    return dirs


def run(args: argparse.Namespace) -> int:
    if not args.compare_runs and args.executor == "local":  # Ray workers import litellm themselves
        from vlmpose_core.process import limit_malloc_arenas

        limit_malloc_arenas()  # before any thread starts: episodes run on threads of this process
        from vlmpose_core.agents.registry import import_litellm_in_background

        import_litellm_in_background(args.model)  # first: it loads while the suite is prepared
    import json
    import sys
    from pathlib import Path

    from vlmpose_core.bench.report import write_outputs
    from itertools import islice

    from vlmpose_core.bench.runner import (
        BenchConfig,
        JobsFailed,
        Progress,
        TaskIndex,
        iter_task_folders,
        read_results,
        stream_jobs,
    )
    from vlmpose_core.bench.suite import generate_suite, write_suite
    from vlmpose_core.errors import VlmposeError

    if args.compare_runs:
        from vlmpose_core.cli.commands.bench_compare import run_bench_compare

        return run_bench_compare(args)
    if not args.out:
        raise VlmposeError("--out DIR is required (the output folder of the run)")
    out = Path(args.out).expanduser()
    if out.exists() and not out.is_dir():
        raise VlmposeError(f"--out {out} is a file; give a folder")
    tracks = args.tracks
    if args.model.split(":", 1)[0] == "human":
        raise VlmposeError(
            "the 'human' agent waits for a person and cannot run a benchmark; "
            "use a model name, heuristic or replay:<session dir>"
        )
    if args.suite != "synthetic" and not Path(args.suite).expanduser().is_dir():
        raise VlmposeError(f"--suite {args.suite} is not a folder; give 'synthetic' or a folder of task folders")
    check_executor(args)

    from vlmpose_core.engine.config import default_of

    base_flags = {w: getattr(args, _ablation_field(w)) != default_of(_ablation_field(w)) for w in _ablation_words()}
    names = [_config_name(base_flags)]
    if args.ablations:
        extra = PAPER_ABLATIONS if args.ablations.strip().lower() == "paper" else args.ablations.split(",")
        for e in extra:
            name = (
                _config_name({**base_flags, **_parse_config(e)})
                if e.strip().lower() not in ("full", "default")
                else "full"
            )
            if name not in names:
                names.append(name)
    from vlmpose_core.cli.commands.loop_options import agent_options

    options = agent_options(args)
    _check_model(args.model, options)
    suite = args.suite
    synthetic = suite == "synthetic"
    rules = "corrected" if synthetic else (args.rules or "corrected")
    if synthetic and args.rules not in (None, "corrected"):
        print(
            "vlmpose bench: --rules applies to Open6DOR V2 task folders; the synthetic suite is scored "
            "with its own criteria (recorded as corrected)",
            file=sys.stderr,
        )
    configs = [
        BenchConfig(
            name=n,
            loop=_loop_config(args, _parse_config(n)),
            model=args.model,
            agent_options=options,
            oracle_target=args.oracle_target,
            rules=rules,
        )
        for n in names
    ]
    from vlmpose_core.secrets import redact_deep

    settings = redact_deep(
        {
            "version": 1,
            "suite": suite if synthetic else str(Path(suite).resolve()),
            "tasks": (args.tasks or 60) if synthetic else args.tasks,
            "seed": args.seed if synthetic else None,
            "tracks": tracks if suite == "synthetic" else None,
            "up": args.up if suite == "synthetic" else None,
            "model": args.model,
            "api_base": options.get("api_base"),
            "oracle_target": args.oracle_target,
            "rules": rules,
            "configs": [{"name": c.name, "loop": c.loop.to_json()} for c in configs],
        }
    )
    out.mkdir(parents=True, exist_ok=True)
    settings_path = out / "bench.json"
    old_rows = read_results(out / "results.jsonl") if settings_path.exists() else []
    if settings_path.exists():
        old = json.loads(settings_path.read_text())
        check_same_rules(out, old, old_rows, rules)
        for key in ("suite", "seed", "tracks", "up", "model", "oracle_target"):  # --tasks may grow or shrink
            if old.get(key) != settings.get(key):
                raise VlmposeError(
                    f"--out {out} holds a run with other settings ({key}: {old.get(key)!r} there, "
                    f"{settings.get(key)!r} now); use the same arguments to resume, or a new --out"
                )
        old_loops = {c["name"]: c["loop"] for c in old.get("configs", [])}
        for c in settings["configs"]:
            if c["name"] in old_loops and old_loops[c["name"]] != c["loop"]:
                raise VlmposeError(
                    f"--out {out} ran configuration '{c['name']}' with other loop settings "
                    f"(views/size/max-iterations); use the same ones to resume, or a new --out"
                )
    from vlmpose_core.bench.runner import RESULTS_KEPT
    from vlmpose_core.errors import writing

    with writing(settings_path, RESULTS_KEPT):
        settings_path.write_text(json.dumps(settings, indent=1))
    # the most jobs the suite can give, known before listing it (a folder without --tasks: not known)
    most = None if settings["tasks"] is None else settings["tasks"] * len(configs)
    finished = len({(r.get("config"), r["task_id"]) for r in old_rows if r.get("config") in names})
    # Ray starts while the tasks are listed, but not for a resume that may have nothing left: one whose count is
    # reached, or any resume of a folder without --tasks (its count is known only once listed; if work is left,
    # Ray starts then)
    may_be_done = finished > 0 and (most is None or finished >= most)
    started = None if may_be_done else start_executor(args, jobs=most)

    if suite == "synthetic":
        n = args.tasks or 60
        dirs = _written_suite(out / "suite", n, seed=args.seed, tracks=tracks, up=args.up)
        if dirs is None:
            print(f"vlmpose bench: generating {n} synthetic tasks (seed {args.seed}) ...", file=sys.stderr, flush=True)
            tasks = generate_suite(n, seed=args.seed, tracks=tracks, up=args.up)
            dirs = write_suite(tasks, out / "suite", seed=args.seed, tracks=tracks, up=args.up)
        root = None
        folders = lambda: iter(dirs)  # noqa: E731 - a fresh pass per configuration
    else:
        root = Path(suite).expanduser()
        if not root.is_dir():
            raise VlmposeError(f"--suite {root} is not a folder; give 'synthetic' or a folder of task folders")
        folders = lambda: islice(iter_task_folders(root), args.tasks)  # noqa: E731 - walked lazily, again per config
    index = TaskIndex.of(folders(), root)  # ids only: no Open6DOR config or image is read before the run
    if not index.ids:
        raise VlmposeError(f"no task folders (task.json or task_config_new5.json) under {root}")
    wanted = {(c.name, task_id) for c in configs for task_id in index.ids}
    n_jobs = len(wanted)
    results_path = out / "results.jsonl"
    done = {(row.get("config"), row["task_id"]) for row in read_results(results_path)} & wanted
    if done:
        print(f"vlmpose bench: resuming: {len(done)} of {n_jobs} tasks already finished", file=sys.stderr, flush=True)
    progress = Progress(total=n_jobs, already=len(done))
    if args.executor == "local" and synthetic:  # Ray workers import it when they start
        prewarm_physical_check()
    jobs = stream_jobs(folders, configs, done, root)
    stopped_early = None
    try:
        _written, interrupted = run_jobs(
            args, jobs, out, done_keys=done, progress=progress, n_jobs=n_jobs - len(done), started=started
        )
    except JobsFailed as exc:  # the finished rows still get their report, then the one line
        stopped_early, interrupted = exc, False

    rows = [r for r in read_results(results_path) if (r.get("config"), r["task_id"]) in wanted]
    latest = {}
    for r in rows:  # keep the last row of each task (a task is written once, but be safe)
        latest[(r.get("config"), r["task_id"])] = r
    rows = list(latest.values())
    summary = write_outputs(out, rows, settings)
    per_config = summary.get("configs") or {names[0]: summary}
    rates = []
    for name, s in per_config.items():
        overall = s["overall"]["success_rate"]
        rates.append(f"{name} {'n/a' if overall is None else f'{overall:.1%}'}")
    errors = sum(s["errors"] for s in per_config.values())
    print(
        f"vlmpose bench: {len(rows)}/{n_jobs} tasks finished, success {', '.join(rates)}, errors {errors}; "
        f"wrote {out / 'results.jsonl'}, {out / 'summary.json'}, {out / 'report.md'}"
    )
    if stopped_early is not None:
        raise stopped_early
    if interrupted:
        print(
            "vlmpose bench: stopped by the user; finished tasks are kept, run the same command again to resume",
            file=sys.stderr,
        )
        return 130
    if rows and all(r["status"] == "error" for r in rows):
        first = next((r["error"] for r in rows if r.get("error")), "see report.md")
        raise VlmposeError(f"every task ended in an error (first: {first}); see {out / 'report.md'}")
    return 0


def check_same_rules(out, old_settings: dict, old_rows: list, rules: str) -> None:
    """Refuse (one line) to resume a run whose bench.json or rows were scored with other rules."""
    from vlmpose_core.errors import VlmposeError

    seen = {old_settings.get("rules", "corrected")}
    seen |= {r["rules"] for r in old_rows if r.get("by_rules") is not None and r.get("rules")}
    if seen - {rules}:
        raise VlmposeError(
            f"--out {out} holds tasks scored with the {', '.join(sorted(seen - {rules}))} rules, "
            f"not {rules}; resume with --rules {sorted(seen - {rules})[0]}, or use a new --out"
        )


# ----------------------------------------------------------------------------- executors (local threads, Ray)


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--executor",
        default="local",
        choices=("local", "ray"),
        help="where episodes run: threads of this process, or Ray workers (pip install 'vlmpose[ray]')",
    )
    from vlmpose_core.cli.values import checked, not_blank, positive_number

    parser.add_argument(
        "--ray-address",
        default=None,
        type=checked(str, not_blank),
        metavar="ADDR",
        help="join the Ray cluster at ADDR (host:port of its head, or 'auto'); "
        "default: start a local Ray for the run (loopback only, no dashboard)",
    )
    parser.add_argument(
        "--rpm",
        type=positive_number(),
        default=None,
        metavar="N",
        help="most requests per minute to each model, for all workers together",
    )
    parser.add_argument(
        "--tpm",
        type=positive_number(),
        default=None,
        metavar="N",
        help="most tokens per minute to each model, for all workers together",
    )


def check_executor(args: argparse.Namespace) -> None:
    """One line before any work when the executor cannot run (Ray missing, an address without Ray)."""
    from vlmpose_core.errors import VlmposeError

    if args.executor != "ray":
        if args.ray_address:
            raise VlmposeError("--ray-address needs --executor ray")
        return
    from vlmpose_core.bench.ray_pool import import_ray

    import_ray(local=args.ray_address is None)


def start_executor(args: argparse.Namespace, jobs: int | None = None):
    """With ``--executor ray``: Ray and its workers starting on a thread (a ``RayStart``), else None.

    jobs : the most episodes the run can have, if known (caps the workers started; :func:`run_jobs` ends
        those beyond the episodes actually left).
    """
    if args.executor != "ray":
        return None
    from vlmpose_core.bench.ray_pool import RayStart

    return RayStart(args.ray_address, concurrency=args.concurrency, jobs=jobs, rpm=args.rpm, tpm=args.tpm)


def run_jobs(args: argparse.Namespace, jobs, out, *, done_keys, progress, n_jobs=None, started=None):
    """Run the (task, config) jobs (an iterable, read lazily) on the chosen executor; (rows written, interrupted).

    n_jobs : how many of ``jobs`` are not done yet (a Ray started here sizes its worker pool by it).
    started : the :func:`start_executor` of this command (Ray already starting), if any.
    """
    if args.executor == "ray":
        from vlmpose_core.bench.ray_pool import run_ray_pool

        return run_ray_pool(
            jobs,
            out,
            concurrency=args.concurrency,
            done_keys=done_keys,
            progress=progress,
            address=args.ray_address,
            rpm=args.rpm,
            tpm=args.tpm,
            n_jobs=n_jobs,
            started=started,
        )
    from vlmpose_core.agents import rate_limits
    from vlmpose_core.bench.runner import run_pool

    if args.rpm or args.tpm:  # the threads of this process share one schedule
        rate_limits.install(rate_limits.LocalLimits(args.rpm, args.tpm))
    try:
        return run_pool(jobs, out, concurrency=args.concurrency, done_keys=done_keys, progress=progress)
    finally:
        rate_limits.install(None)
