"""`mocap-retrieval` command line.

Each job declares its options in one place: its `JobOptions` subclass (a Beam `PipelineOptions`
subclass) in `pipelines/options.py`; this module builds the parser from them, checks a job's
inputs before any work starts and runs the job.

Arguments that are neither the job's options nor options Beam itself defines (`--runner`,
`--direct_num_workers`, `--project`, ...) are an error (exit status 2), never discarded.
Usage errors exit with 2, failed jobs with 1; both print one line on stderr (`--verbose`:
the traceback too).
"""

from __future__ import annotations

import argparse
import datetime
import difflib
import json
import logging
import sys


class _DropBeamNoise(logging.Filter):
    """Beam's Google-Cloud client warns at import time when the optional GCP libraries are not
    installed ('apitools not found ...'); without the [gcp] extra that is only noise."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("apitools not found")


_NOISE_FILTER = _DropBeamNoise()
logging.getLogger().addFilter(_NOISE_FILTER)

from apache_beam.options.pipeline_options import PipelineOptions, _BeamArgumentParser  # noqa: E402

from . import printing  # noqa: E402
from .options import (  # noqa: E402
    BEAM_JOBS,
    JOBS,
    BothSpellings,
    EvaluateOptions,
    FitWeightsOptions,
    IndexOptions,
    JobOptions,
    QueryOptions,
    SampleOptions,
    add_verbose,
    limits_of,
    reader_options_of,
)

__all__ = ["main", "build_parser", "JobOptions", "IndexOptions", "QueryOptions", "EvaluateOptions",
           "FitWeightsOptions", "SampleOptions", "JOBS", "UsageError"]

PROG = "mocap-retrieval"


class UsageError(Exception):
    """A mistake in the command line or its inputs: one line on stderr, exit status 2."""


EPILOG = ("Every option can also be written with '_' for '-' (--top_k), as Flex Template parameters are. "
          "Beam pipeline options (--runner, --direct_running_mode, --direct_num_workers, --project, ...) are accepted "
          "where a job runs a pipeline; anything else is an error.")


class _HelpFormatter(argparse.HelpFormatter):
    def _format_action_invocation(self, action):
        aliases = getattr(action, "spelling_aliases", ())
        if not aliases:
            return super()._format_action_invocation(action)
        shown = argparse.Action(option_strings=[o for o in action.option_strings if o not in aliases], dest=action.dest,
                                nargs=action.nargs, metavar=action.metavar, type=action.type, choices=action.choices)
        return super()._format_action_invocation(shown)


class _Parser(_BeamArgumentParser):
    """One line per usage error ('<prog>: error: <message>; see <prog> --help'), exit status 2."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def parse_known_args(self, args=None, namespace=None):
        self._seen_args = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(args, namespace)

    def error(self, message):
        if message.startswith("the following arguments are required"):
            # a misspelt required option (--ouput) is reported as the option it meant to be, not as a missing one
            known = {o for a in self._actions for o in a.option_strings}
            missing = [m.strip() for m in message.split(":", 1)[1].split(",")]
            for arg in getattr(self, "_seen_args", ()):
                name = arg.split("=", 1)[0]
                if name.startswith("--") and name not in known:
                    close = difflib.get_close_matches(name, missing, n=1)
                    if close:
                        message = f"unknown option {name}; did you mean {close[0]}?"
                        break
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Content-based motion-capture retrieval on Apache Beam.", epilog=EPILOG)
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details; show the traceback of a failure")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    for cls in JOBS.values():
        sp = sub.add_parser(cls.command, help=cls.help, description=cls.description or cls.help, epilog=EPILOG)
        cls._add_argparse_args(sp)

    mp = sub.add_parser("models", help="pose models: where they are, and fetching the default one")
    msub = mp.add_subparsers(dest="models_command", required=True, metavar="fetch|where", parser_class=_Parser)
    mf = BothSpellings(msub.add_parser("fetch", help="download BlazePose from the official mediapipe wheel on PyPI and convert it to ONNX"))
    mf.add_argument("--cache-dir", default=None, help="default: the user cache (~/.cache/mocap-retrieval/models)")
    mf.add_argument("--method", default="onnx", choices=["onnx", "tflite"], help="onnx: tf2onnx in a throw-away venv (default); tflite: run the .tflite with OpenCV")
    mf.add_argument("--force", action="store_true")
    add_verbose(mf, json_summary=False)
    add_verbose(BothSpellings(msub.add_parser("where", help="print the model directory queries would use")), json_summary=False)
    return parser


# ---------------------------------------------------------------------------------------------
# Beam's own options: the only pass-through.


def _beam_parser(with_dask: bool) -> argparse.ArgumentParser:
    if with_dask:
        try:
            import apache_beam.runners.dask.dask_runner  # noqa: F401  (registers DaskOptions)
        except ImportError:
            pass
    parser = _BeamArgumentParser(allow_abbrev=False)
    for cls in {str(c): c for c in PipelineOptions.__subclasses__()}.values():
        cls._add_argparse_args(parser)
    return parser


def split_beam_args(command: str, rest: list[str], job_parser: argparse.ArgumentParser | None = None) -> list[str]:
    """The arguments the job's parser left over must all be Beam pipeline options; returns them
    unchanged, or raises UsageError naming the first one that is not."""
    if not rest:
        return []
    unknown = _beam_parser(False).parse_known_args(rest)[1]
    if unknown:
        unknown = _beam_parser(True).parse_known_args(rest)[1]
    if not unknown:
        if command not in BEAM_JOBS:
            raise UsageError(f"{rest[0]} is a Beam pipeline option; `{command}` runs no pipeline")
        return list(rest)
    bad = unknown[0]
    if not bad.startswith("-"):
        raise UsageError(f"unexpected argument {bad!r} (every input is given with an option, e.g. --input 'DIR/**')")
    name = bad.split("=", 1)[0]
    known = []
    if job_parser is not None:
        known = [o for a in job_parser._actions for o in a.option_strings if o.startswith("--") and o not in getattr(a, "spelling_aliases", ())]
    close = difflib.get_close_matches(name, known, n=1) or difflib.get_close_matches(
        name, [o for a in _beam_parser(True)._actions for o in a.option_strings], n=1)
    hint = f"; did you mean {close[0]}?" if close else ""
    raise UsageError(f"unknown option {name}{hint} (neither a `{command}` option nor a Beam pipeline option)")


def _subparser(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command]


# ---------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args, rest = parser.parse_known_args(argv)
    except SystemExit as exc:  # argparse: usage error (2) or --help (0), already printed
        return int(exc.code or 0)
    verbose = bool(getattr(args, "verbose", False))
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    prog = f"{PROG} {args.command}"
    try:
        job_parser = _subparser(parser, args.command)
        beam_args = split_beam_args(args.command, rest, job_parser)
        options = PipelineOptions(beam_args)
        if not verbose and _runs_locally(options) and not any(a.startswith("--default_sdk_harness_log_level") for a in beam_args):
            # local worker processes (--direct_running_mode=multi_processing) log INFO by default
            beam_args = [*beam_args, "--default_sdk_harness_log_level=ERROR"]
            options = PipelineOptions(beam_args)
        return _run(args, options)
    except UsageError as exc:
        if verbose:
            logging.exception("usage error")
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a failed job: one line, the traceback with --verbose
        if verbose:
            logging.exception("%s failed", prog)
        first = (str(exc).strip().splitlines() or [""])[0]
        hint = "" if verbose else " (--verbose shows the traceback)"
        print(f"{prog}: failed: {type(exc).__name__}: {first}{hint}", file=sys.stderr)
        return 1


# ---------------------------------------------------------------------------------------------
# Checks before any work starts: each mistake is one UsageError naming the option and the fix.


def _is_local(path: str) -> bool:
    return "://" not in path


def check_patterns(option: str, patterns: list[str]) -> list[str]:
    """The patterns together must match at least one file (a pattern that matches nothing while
    others do gets a warning line); returns the matched files."""
    import os

    from mocap_retrieval.transforms.matching import InputMatchError, find_matches

    files, empty = [], []
    for pattern in patterns:
        if _is_local(pattern) and os.path.isdir(pattern):
            raise UsageError(f"{option} {pattern} is a directory; give a file pattern such as '{os.path.join(pattern, '**')}'")
        try:  # the job's own matching (odd entries count: they become error rows)
            got = [f.path for f in find_matches(pattern)]
        except InputMatchError as exc:
            raise UsageError(f"{option}: {exc}") from None
        if not got:
            empty.append(pattern)
        files += got
    if not files:
        which = empty[0] if len(empty) == 1 else " ".join(empty)
        raise UsageError(f"{option} {which} matches no file; check the path (quote patterns with * so the shell does not expand them)")
    for pattern in empty:
        print(f"{PROG}: warning: {option} {pattern} matches no file (the other patterns match {len(files)})", file=sys.stderr)
    return files


def check_output_dir(option: str, path: str) -> None:
    import os

    if _is_local(path):
        p = os.path.abspath(path)
        if os.path.exists(p) and not os.path.isdir(p):
            raise UsageError(f"{option} {path} is a file; give a directory (it is created when missing)")
        parent = p
        while parent and not os.path.exists(parent):
            parent = os.path.dirname(parent)
        if parent and not os.path.isdir(parent):
            raise UsageError(f"{option} {path}: {parent} is a file; give a directory")
        if parent and not os.access(parent, os.W_OK):
            raise UsageError(f"{option} {path}: {parent} is not writable; give a directory you can write to")


def check_labels(option: str, path: str | None) -> None:
    if not path:
        return
    from apache_beam.io.filesystems import FileSystems

    from mocap_retrieval.transforms.rows import parse_labels

    try:
        f = FileSystems.open(path)
    except Exception:
        raise UsageError(f"{option} {path}: no such file; give a labels CSV with the columns path,label[,performer][,source]") from None
    ambiguous: list = []
    try:
        with f:
            parse_labels(f, ambiguous)  # streamed and line-bounded, as the job reads it
    except ValueError as exc:
        if "needs at least the columns" not in str(exc):
            raise UsageError(f"{option} {path}: {exc}") from None
        import csv
        import io

        with FileSystems.open(path) as f:
            first = f.read(65536).decode("utf-8-sig", "replace").splitlines()[:1]
        header = next(csv.reader(io.StringIO(first[0] if first else "")), [])
        raise UsageError(f"{option} {path} has the columns {','.join(header) or '(none)'}; a labels CSV needs at least the columns path,label") from None
    if ambiguous:
        shown = "; ".join(f"{name}: {' / '.join(labels)}" for name, labels in ambiguous[:3])
        print(f"warning: {option} {path}: {len(ambiguous)} file name(s) listed with different labels ({shown}"
              f"{' ...' if len(ambiguous) > 3 else ''}); those files get no label", file=sys.stderr)


def check_index(option: str, path: str) -> None:
    from ..transforms import tables

    if _is_local(path):
        import os

        if not os.path.isdir(path):
            raise UsageError(f"{option} {path}: no such directory; build an index first: mocap-retrieval index --input 'DIR/**' --output {path}")
    if not tables.current_files(path, "signatures"):
        raise UsageError(f"{option} {path} holds no signature table; build it with: mocap-retrieval index --input 'DIR/**' --output {path}")
    from ..transforms.index_table import IndexTable, TableVersionError

    try:  # an index of another signature / normalization version: said before any work starts
        IndexTable(path)
    except TableVersionError as exc:
        raise UsageError(f"{option} {exc}") from None


def check_weights(option: str, path: str | None, config: str) -> None:
    if not path:
        return
    from .query import load_weights

    try:
        load_weights(path, config)
    except FileNotFoundError:
        raise UsageError(f"{option} {path}: no such file; write one with: mocap-retrieval fit-weights --index DIR --labels CSV --output {path}") from None
    except json.JSONDecodeError as exc:
        raise UsageError(f"{option} {path} is not JSON ({exc.msg} at line {exc.lineno} column {exc.colno}); "
                         f"give a weights file written by `mocap-retrieval fit-weights`") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"{option} {path} is not a weights file for --config {config} ({exc}); "
                         f"give one written by `mocap-retrieval fit-weights --config {config}`") from None


def _runs_locally(options: PipelineOptions) -> bool:
    runner = (options.get_all_options().get("runner") or "DirectRunner")
    return any(name in str(runner) for name in ("DirectRunner", "PrismRunner", "Direct", "Prism"))


def check_models(args, query_files: list[str], options: PipelineOptions) -> None:
    """Video queries need the pose model: checked here when the pipeline runs on this machine
    (distributed workers resolve their own model directory)."""
    from mocap_retrieval.transforms.readers import is_video_name

    videos = [f for f in query_files if is_video_name(f)]
    if not videos or not (_runs_locally(options) or args.model_dir):
        return
    from mocap_retrieval.transforms.video import models

    try:
        if args.model_dir and models.is_remote(args.model_dir):
            # Only looked up (workers copy it into their model cache): nothing is downloaded here.
            found = [models.remote_file_size(f"{args.model_dir.rstrip('/')}/{rel}")
                     for rel in (models.LANDMARK_FULL, models.LANDMARK_FULL_TFLITE)]
            if not any(size is not None for size in found):
                raise models.ModelNotFound(args.model_dir)
        else:
            models.landmark_model_path(args.model_dir)
    except models.ModelNotFound as exc:
        if "cannot read the model directory" in str(exc):
            raise UsageError(f"--model-dir: {exc}") from None
        where = args.model_dir or models.default_model_dir()
        opt = "--model-dir" if args.model_dir else "--queries"
        raise UsageError(f"{opt}: video queries ({videos[0]}{' ...' if len(videos) > 1 else ''}) need the pose model, not found in {where}; "
                         "run `mocap-retrieval models fetch` once (downloads BlazePose from PyPI, a few minutes) or give --model-dir") from None


def preflight(args, options: PipelineOptions) -> dict:
    """Checks a job's arguments before any work starts; returns what it found (matched files)."""
    found: dict = {}
    if args.command == "index":
        _iso_time("--indexed-at", args.indexed_at)
        check_output_dir("--output", args.output)
        check_labels("--labels", args.labels)
        # A watched folder may start empty: files are picked up as they land.
        found["inputs"] = ([] if getattr(args, "watch", False) or getattr(args, "allow_empty", False)
                           else check_patterns("--input", args.input))
    elif args.command in ("query", "evaluate"):
        check_index("--index", args.index)
        check_output_dir("--output", args.output)
        if args.export_skeletons:
            check_output_dir("--export-skeletons", args.export_skeletons)
        check_labels("--labels", args.labels)
        check_weights("--weights", args.weights, args.config)
        found["queries"] = [] if getattr(args, "watch", False) else check_patterns("--queries", args.queries)
        check_models(args, found["queries"], options)
        if getattr(args, "top_k", 0) is not None and getattr(args, "top_k", 0) < 0:
            raise UsageError("--top-k must be 0 (all) or more")
    elif args.command == "fit-weights":
        check_index("--index", args.index)
        check_labels("--labels", args.labels)
        import os

        if _is_local(args.output) and os.path.isdir(args.output):
            raise UsageError(f"--output {args.output} is a directory; give the weights file to write (e.g. {os.path.join(args.output, 'weights.json')})")
    elif args.command == "sample":
        check_output_dir("--workdir", args.workdir)
    return found


def _iso_time(option: str, value: str | None):
    if not value:
        return None
    try:
        return datetime.datetime.fromisoformat(value)
    except ValueError:
        raise UsageError(f"{option} {value!r} is not an ISO time; write it as 2026-01-31T12:00:00+00:00") from None


def _print_summary(summary: dict) -> None:
    json.dump(summary, sys.stdout, indent=2, default=str)
    sys.stdout.write("\n")


def _progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _video_frames(paths: list[str]) -> int | None:
    """Frames of the local video queries (read from the container header; None if unknown)."""
    from mocap_retrieval.transforms.readers import is_video_name

    total = 0
    for p in paths:
        if not is_video_name(p):
            continue
        if not _is_local(p):
            return None
        import cv2

        cap = cv2.VideoCapture(p)
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        cap.release()
        total += int(n * min(30.0, fps) / fps) if n > 0 else 0  # decoded at (at most) 30 fps
    return total


def _run(args, options: PipelineOptions) -> int:
    found = preflight(args, options)
    as_json = getattr(args, "json", False)
    if args.command == "index":
        from .index import IndexJob, run_index

        job = IndexJob(
            inputs=args.input,
            output=args.output,
            labels=args.labels,
            incremental=args.incremental,
            limits=limits_of(args),
            reader_options=reader_options_of(args),
            indexed_at=_iso_time("--indexed-at", args.indexed_at),
            num_shards=args.num_shards,
            metric=args.metric,
            allow_empty=args.allow_empty,
            max_delete_fraction=args.max_delete_fraction,
            prune=args.prune,
            keep_generations=args.keep_generations,
        )
        if args.watch:  # streaming: one JSON line per commit, then a summary line
            from .watch import run_watch_index, watch_options

            run_watch_index(job, watch_options(args), options)
            return 0
        _progress(f"index: {len(found['inputs'])} files matched by --input; reading and indexing them ...")
        from mocap_retrieval.transforms.matching import InputMatchError

        from ..transforms.tables import TableError

        try:
            summary = run_index(job, options)
        except (InputMatchError, TableError) as exc:  # an operator's mistake or a refused commit: nothing committed
            raise UsageError(str(exc)) from exc
        if as_json:
            _print_summary(summary)
        else:
            printing.print_index_summary(summary, sys.stdout)
        return 0
    if args.command in ("query", "evaluate"):
        from .query import QueryJob, run_evaluate, run_query

        job = QueryJob(
            index=args.index,
            queries=args.queries,
            output=args.output,
            top_k=getattr(args, "top_k", None),
            config=args.config,
            weights=args.weights,
            labels=args.labels,
            exclude_self=args.exclude_self,
            exclude_same_performer=args.exclude_same_performer,
            shard_size=args.shard_size,
            limits=limits_of(args),
            reader_options=reader_options_of(args),
            num_shards=args.num_shards,
            model_dir=args.model_dir,
            export_skeletons=args.export_skeletons,
            shortlist=getattr(args, "shortlist", None),
            metric=args.metric,
        )
        if getattr(args, "watch", False):
            from .watch import run_watch_query, watch_options

            run_watch_query(job, watch_options(args), options)
            return 0
        frames = _video_frames(found["queries"])
        video = f", {frames} video frames to track (about {max(1, round(frames / 25))} s)" if frames else ""
        _progress(f"{args.command}: {len(found['queries'])} query files matched by --queries{video}; ranking against {args.index} ...")
        summary = (run_query if args.command == "query" else run_evaluate)(job, options)
        if as_json:
            _print_summary(summary)
        elif args.command == "query":
            printing.print_query_summary(summary, sys.stdout)
        else:
            printing.print_evaluate_summary(summary, sys.stdout)
        return 0
    if args.command == "fit-weights":
        from .fit import run_fit_weights

        _progress(f"fit-weights: fitting on the labelled clips of {args.index} ...")
        summary = run_fit_weights(args.index, args.labels, args.output, args.config)
        if as_json:
            _print_summary(summary)
        else:
            printing.print_fit_summary(summary, sys.stdout, args.output)
        return 0
    if args.command == "sample":
        return _sample(args, options)
    if args.command == "models":
        from mocap_retrieval.transforms.video import default_model_dir, fetch_models

        if args.models_command == "fetch":
            _progress(fetch_notice(args.cache_dir, args.method))
            print(fetch_models(args.cache_dir, method=args.method, force=args.force))
        else:
            print(default_model_dir())
        return 0
    raise UsageError(f"unknown command {args.command}")


def fetch_notice(cache_dir=None, method: str = "onnx") -> str:
    """What `models fetch` downloads, and how long it may take (said before it starts)."""
    from mocap_retrieval.transforms.video.models import CONVERTER_REQUIREMENTS, MEDIAPIPE_WHEEL, user_cache_dir

    where = cache_dir or user_cache_dir()
    text = (f"fetching the BlazePose pose model: the official {MEDIAPIPE_WHEEL['requirement']} wheel from PyPI "
            f"(pinned sha256; only the model file is kept)")
    if method == "onnx":
        text += (f", converted to ONNX with {' and '.join(CONVERTER_REQUIREMENTS)} in a throw-away virtual environment "
                 "(about 600 MB of downloads); 2 to 5 minutes on a fresh machine")
    return text + f"; once, cached in {where}"


def _expectation(results: list[dict], expected: str, n_in_index: int, out) -> None:
    """One line: how many of the top results have the expected label (computed, not assumed)."""
    top = sorted(results, key=lambda r: r["rank"])[: max(1, min(n_in_index, 10))]
    hits = sum(1 for r in top if r.get("clip_label") == expected)
    out.write(f"  expected: {expected} clips first ({n_in_index} in the index); the top {len(top)} hold {hits} {expected} clips\n")


def _sample(args, options) -> int:
    from pathlib import Path

    from ..transforms import tables
    from .index import IndexJob, run_index
    from .query import QueryJob, run_query
    from .sample import WALK_CROP, fetch_sample_data, merge_labels, shared_inputs

    workdir = Path(args.workdir).resolve()
    data = fetch_sample_data(workdir)
    inputs, labels = [data["clips"]], data["labels"]
    shared = None if args.no_shared else Path(args.shared) if args.shared else Path.cwd().parent / "shared"
    found = shared_inputs(shared) if shared else None
    if found:
        patterns, manifest = found
        inputs += patterns
        merged = merge_labels(labels, manifest, workdir / "data" / "all_labels.csv")
        labels = str(merged)
        _progress(f"indexing the sample clips and {shared}/data/mocap ...")
    else:
        _progress("indexing the 20 sample clips (no ../shared found) ...")
    index_dir = workdir / "index"
    # metric="none": a metric learned from these labels would rank with the answer key (the
    # MoCap query's own label among them); the sample shows the signature distance alone.
    summary = run_index(IndexJob(inputs=inputs, output=str(index_dir), labels=labels, metric="none"), options)
    print(f"index: {summary['signatures']} clips, {summary['errors']} error rows in {summary['seconds']} s -> {printing.show_path(str(index_dir))}")
    index_labels = [r["label"] for r in tables.read_table(str(index_dir), "signatures").select(["label"]).to_pylist()]

    # MoCap as query: the DeepMimic walk, ranked against the index without itself.
    out = workdir / "results-mocap"
    _progress(f"\nMoCap query: {Path(data['mocap_query']).name} (a walk), against the index without itself ...")
    q = run_query(QueryJob(index=str(index_dir), queries=[data["mocap_query"]], output=str(out), labels=labels, top_k=8,
                           exclude_self=True, metric="none"), options)
    results = tables.read_table(str(out), "results").to_pylist()
    printing.print_rankings(results, sys.stdout, per_query=8)
    _expectation(results, "walk", index_labels.count("walk") - 1, sys.stdout)
    print(f"  ({q['seconds']} s; tables in {printing.show_path(str(out))})")

    # Video as query: the woman walking across the lawn in the sports2d demo.
    if data["video"]:
        model_dir = _model_dir_or_fetch(workdir)
        out = workdir / "results-video"
        f0, f1 = WALK_CROP["frames"]
        _progress(f"\nvideo query: {printing.show_path(data['video'])}: a woman walking from right to left across a lawn "
                  f"(frames {f0}-{f1 - 1} of the sports2d demo, cropped to the lawn); tracking {f1 - f0} frames ...")
        q = run_query(QueryJob(index=str(index_dir), queries=[data["video"]], output=str(out), top_k=8, model_dir=model_dir,
                               export_skeletons=str(workdir / "skeletons"), metric="none"), options)
        results = tables.read_table(str(out), "results").to_pylist()
        printing.print_rankings(results, sys.stdout, per_query=8)
        if results:
            _expectation(results, "walk", index_labels.count("walk"), sys.stdout)
        printing.print_errors(tables.read_table(str(out), "errors").to_pylist(), sys.stdout, what="query error")
        print(f"  ({q['seconds']} s; tables in {printing.show_path(str(out))}; the reconstructed skeleton as BVH in "
              f"{printing.show_path(str(workdir / 'skeletons'))})")
    return 0


def _model_dir_or_fetch(workdir) -> str:
    """The pose model: ../shared/models or the user cache; fetched from PyPI when absent."""
    from mocap_retrieval.transforms.video import default_model_dir
    from mocap_retrieval.transforms.video.models import landmark_model_path

    try:
        landmark_model_path(default_model_dir())
        return str(default_model_dir())
    except Exception:
        import subprocess

        _progress("no pose model found in " + str(default_model_dir()))
        # In a child process (it says what it downloads): the conversion check loads TensorFlow-
        # converted and OpenCV models whose native threads must not outlive this process's pipelines.
        subprocess.run([sys.executable, "-m", "mocap_retrieval.pipelines.cli", "models", "fetch"], check=True, stdout=subprocess.DEVNULL)
        return str(default_model_dir())


if __name__ == "__main__":
    sys.exit(main())
