"""`vlmpose run`: the closed loop from start to end, headless; writes result.json and the session.

The session folder is ``--out`` itself (``session.json``, ``steps.jsonl``, ``images/``,
``result.json``). Running again with the same ``--out`` resumes the session from its last
completed step (after a crash or Ctrl-C); a session that ended with a step error retries
that step on a new branch.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

HELP = "run the closed loop on a scene and an instruction; writes result.json and the session to --out"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vlmpose_core.cli.scene_args import add_scene_arguments
    from vlmpose_core.cli.commands.loop_options import add_config_arguments, add_loop_arguments, add_model_arguments
    from vlmpose_core.cli.values import model_name, path_value

    add_scene_arguments(parser, required=True)
    parser.add_argument(
        "--instruction",
        default=None,
        metavar="TEXT",
        help="what the scene should look like (required, except for Open6DOR task folders, which carry their own)",
    )
    add_model_arguments(parser)
    for role in ("evaluator", "proposer"):
        parser.add_argument(
            f"--{role}-model", default=None, type=model_name, metavar="NAME", help=f"model for the {role} only"
        )
    parser.add_argument("--target", default=None, metavar="NAME", help="target object (skips selection)")
    parser.add_argument("--related", nargs="*", default=[], metavar="NAME", help="related objects (with --target)")
    add_loop_arguments(parser)
    add_config_arguments(parser, ("elevation_deg", "evaluator_axes", "final_check"))
    parser.add_argument(
        "--prompts", default=None, type=path_value, metavar="DIR", help="folder of <template>.txt overriding prompts"
    )
    parser.add_argument(
        "--out", required=True, type=path_value, metavar="DIR", help="output folder (result.json + session)"
    )
    parser.add_argument(
        "--embed-scene",
        action="store_true",
        help="copy the scene into the session (<out>/scene/), so the folder reopens on any machine",
    )


class _Progress:
    """Step and elapsed seconds of the call in flight, on stderr (one updating line on a terminal)."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.label, self.t0 = "start", time.monotonic()

    def start(self, label: str) -> None:
        self.label, self.t0 = label, time.monotonic()
        self._stop.clear()
        if not self.tty:
            print(f"vlmpose run: {label} ...", file=sys.stderr, flush=True)
        self._thread = threading.Thread(target=self._tick, daemon=True)
        self._thread.start()

    def _tick(self) -> None:
        period = 0.5 if self.tty else 15.0
        while not self._stop.wait(period):
            elapsed = time.monotonic() - self.t0
            if self.tty:
                print(f"\r\033[Kvlmpose run: {self.label} ... {elapsed:.1f} s", end="", file=sys.stderr, flush=True)
            else:
                print(f"vlmpose run: {self.label} still running, {elapsed:.0f} s", file=sys.stderr, flush=True)

    def end(self, text: str) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        from vlmpose_core.cli.fields import as_flags
        from vlmpose_core.secrets import redact

        elapsed, text = time.monotonic() - self.t0, redact(as_flags(text))  # a step's error names fields
        prefix = "\r\033[K" if self.tty else ""
        print(f"{prefix}vlmpose run: {self.label}: {text} ({elapsed:.1f} s)", file=sys.stderr, flush=True)


def _describe(rec) -> str:
    """One line on what a finished step did (typed answers; the same words as the answer's fields)."""
    from vlmpose_core.engine.answers import EulerProposal

    a = rec.answer
    if rec.error:
        return f"error: {rec.error}"
    if a is None:
        return "no answer"
    if rec.kind == "select_view":
        return f"view {a.image_number}"
    if rec.kind == "select_target":
        return f"target {rec.target}, related {', '.join(rec.related) or 'none'}"
    if rec.kind == "evaluate":
        return f"faithful: {a.faithfulness} (view {a.image_number})"
    if rec.kind == "propose":
        rot = list(a.rotation) if isinstance(a, EulerProposal) else f"{a.angle} deg about {a.dominant_rotation_axis}"
        return f"translation {list(a.translation)}, rotation {rot}"
    return "pose updated"


def run(args: argparse.Namespace) -> int:
    from vlmpose_core.agents.registry import import_litellm_in_background

    for model in {args.model, args.evaluator_model, args.proposer_model} - {None}:
        if import_litellm_in_background(model):  # first: it loads while the scene is loaded and rendered
            break
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.cli.scene_args import scene_args_of, scene_from_args
    from vlmpose_core.agents.registry import Engine
    from vlmpose_core.cli.commands.loop_options import agent_options, loop_config_of
    from vlmpose_core.agents.registry import make_agent
    from vlmpose_core.engine.session import Session

    if "human" in (args.model, args.evaluator_model, args.proposer_model):
        raise VlmposeError(
            "--model human waits for a person at every step; use the viewer "
            "(vlmpose-viewer --model human) or choose a model"
        )
    out = Path(args.out).expanduser()
    if out.exists() and not out.is_dir():
        raise VlmposeError(f"--out {out} is a file; give a folder")
    scene = scene_from_args(args)
    instruction = args.instruction or scene.metadata.get("instruction")
    if not instruction:
        raise VlmposeError(
            "--instruction TEXT is required: say what the scene should look like, "
            'e.g. --instruction "Place the mug to the left of the plate"'
        )
    options = agent_options(args)
    config = loop_config_of(args)
    role_models = {r: m for r, m in (("evaluator", args.evaluator_model), ("proposer", args.proposer_model)) if m}
    for name in {args.model, *role_models.values()}:  # a bad model name or a missing key: one line, nothing written
        make_agent(name, **options)
    resumed = Session.exists(out)
    if resumed:
        engine = Engine.open(
            out,
            scene=scene,
            agent_options=options,
            prompt_dir=args.prompts,
            named_models={args.model, *role_models.values()},
        )
    else:
        engine = Engine.create(
            scene,
            instruction,
            model=args.model,
            role_models=role_models,
            agent_options=options,
            config=config,
            target=args.target,
            related=args.related,
            session_dir=out,
            scene_args=scene_args_of(args),
            prompt_dir=args.prompts,
        )
    try:
        _prepare(engine, args, out, scene, instruction, config, role_models, resumed=resumed)
        result, waiting = _drive(engine, scene)
    finally:
        engine.close()  # after the last write: the session's lock goes with it
    print(
        f"vlmpose run: {result['status']} after {result['iterations']} action(s); wrote {out / 'result.json'}",
        file=sys.stderr,
    )
    if waiting:
        raise VlmposeError(
            "the next step waits for a person's answer (model 'human'); use the viewer for --model human"
        )
    if result["status"] in ("faithful", "max_iterations"):
        return 0
    raise VlmposeError(result["error"] or f"the run ended with status {result['status']}")


def _prepare(
    engine, args: argparse.Namespace, out: Path, scene, instruction: str, config, role_models: dict, *, resumed: bool
) -> None:
    """Before the first step: a resumed session must match the command line, every role's agent can
    be made, a torn tail is cut, the loop's continue policy applies (a failed step runs again, a
    stopped run resumes), and the scene is embedded when asked."""
    from vlmpose_core.engine.session_scene import embed_scene
    from vlmpose_core.engine.vocab import ROLES
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.secrets import redact

    if resumed:
        if engine.instruction not in (instruction, redact(instruction)):  # stored redacted: a key in it is not kept
            raise VlmposeError(
                f"--out {out} holds a session for another instruction "
                f'("{engine.instruction}"); choose another --out to start a new one'
            )
        _check_resume_settings(
            engine, out, scene, config, {**{r: args.model for r in engine.models}, **role_models}, args
        )
    for role in ROLES:
        engine.agent(role)  # the models in use (a resumed session may have changed one), before any event
    if resumed:
        engine.session.repair()  # a torn steps.jsonl tail is cut (and said so) before the first step
        note = engine.continue_run()
        print(
            f"vlmpose run: resuming the session in {out} at step {len(engine.steps)}" + (f" ({note})" if note else ""),
            file=sys.stderr,
        )
    if args.embed_scene and scene.source is not None:
        embed_scene(engine.session, scene.source)


def _drive(engine, scene) -> tuple[dict, bool]:
    """Run steps to the end with a progress line; result.json is written once, however the run ends."""
    from vlmpose_core.errors import VlmposeError

    progress = _Progress()
    try:
        while (nxt := engine.next_step()) is not None:
            kind, iteration, model = nxt
            label = f"step {len(engine.steps)} {kind}"
            if iteration:
                label += f" (iteration {iteration}/{engine.config.max_iterations})"
            if model:
                label += f" [{model}]"
            progress.start(label)  # the time shown covers rendering the inputs and the call
            rec = engine.step()
            progress.end(_describe(rec))
    except KeyboardInterrupt:
        progress.end("interrupted")
        reason = "interrupted; run again with the same --out to resume"
        if not engine.running:
            engine.stop(reason)
        _write_result(engine, scene, status="stopped", error=reason)
        raise
    except VlmposeError as exc:
        progress.end(f"error: {exc}")
        _write_result(engine, scene, status="error", error=str(exc))
        raise
    return _write_result(engine, scene), engine.waiting_for_person


def _check_resume_settings(engine, out: Path, scene, config, models: dict, args: argparse.Namespace) -> None:
    """Resuming continues the recorded run: refuse a different frame, scene arguments, loop settings,
    models, prompt folder or given target/related objects, and recorded routing (API base, router file,
    key variable, cache folder) the command line does not give again."""
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.cli.fields import flag_of
    from vlmpose_core.cli.scene_args import scene_args_of
    from vlmpose_core.engine.config import default_of
    from vlmpose_core.engine.session_header import recorded_scene_spec, routing_words

    header = engine.session.header if engine.session is not None else {}
    recorded = header.get("frame")
    problems = []
    old_args = recorded_scene_spec(header.get("scene") or {})
    new_args = scene_args_of(args)
    # a scene recorded by content hash was checked by Engine.open: at another path it is the same scene
    moved_ok = ("scene", "rgbd") if ((header.get("scene") or {}).get("ref") or {}).get("sha256") else ()
    problems += [
        _setting_change(flag_of(key), old_args[key], new_args.get(key), False)
        for key in old_args
        if key in new_args and old_args[key] != new_args[key] and key not in ("up", "front", *moved_ok)
    ]
    prompts = None if args.prompts is None else str(Path(args.prompts).expanduser().resolve())
    if header.get("prompt_dir") != prompts:
        problems.append(f"--prompts {header.get('prompt_dir')} (now {prompts})")
    if (header.get("target"), list(header.get("related") or [])) != (args.target, list(args.related or [])):
        problems.append(
            f"--target {header.get('target')} --related {' '.join(header.get('related') or []) or '-'} "
            f"(now {args.target} {' '.join(args.related or []) or '-'})"
        )
    if recorded and recorded != scene.frame.to_json():
        problems.append(
            f"frame up {recorded['up']} front {recorded['front']} (now up {scene.frame.to_json()['up']} "
            f"front {scene.frame.to_json()['front']})"
        )
    old, new = engine.config.to_json(), config.to_json()
    problems += [
        _setting_change(flag_of(key), old[key], new[key], default_of(key))
        for key in old
        if key in new and old[key] != new[key]
    ]
    problems += [
        f"{role} model {spec['model']} (now {models[role]})"
        for role, spec in engine.models.items()
        if role in models and spec["model"] != models[role]
    ]
    if problems:
        engine.close()
        raise VlmposeError(
            f"--out {out} holds a session recorded with {'; '.join(problems)}; run again with the "
            "same settings to resume it, or choose another --out to start a new run"
        )
    if engine.routing_to_confirm:  # a session's files never choose where requests go or which files are used
        engine.close()
        raise VlmposeError(
            f"--out {out} holds a session recorded with {routing_words(engine.routing_to_confirm)}, "
            "which this command line does not give; a session's files never choose where requests "
            "go: give the same options again to resume it (nothing was called)"
        )


def _write_result(engine, scene, *, status: str | None = None, error: str | None = None) -> dict:
    """``<out>/result.json`` (the engine writes it) and, for an Open6DOR task folder, its prediction."""
    import json

    result = json.loads(engine.write_result(status=status, error=error).read_text())
    task = (scene.metadata or {}).get("open6dor_task")
    if task:
        from vlmpose_core.open6dor.predictions import write_prediction

        write_prediction(task, result)
    return result


def _setting_change(flag: str, old, new, default) -> str:
    """A recorded setting and the one given now, as the flag says them: a switch (``--no-multiview``, ``--split``)
    as given or not (its value is the field's, which a ``--no-`` flag turns off), any other flag with its values."""
    if isinstance(old, bool) and isinstance(new, bool):
        return f"{flag} {'given' if old != default else 'not given'} (now {'given' if new != default else 'not given'})"
    return f"{flag} {old} (now {new})"
