"""`mocap-retrieval` command line.

Each job declares its options in one place: a `JobOptions` subclass (a Beam `PipelineOptions`
subclass) whose `_add_argparse_args` adds them, exactly as Beam's own option classes do. To add
an option to a job, add one `parser.add_argument(...)` line there (and regenerate the Flex
Template metadata: `python deploy/dataflow/make_metadata.py index query`). Every long option is
accepted with `-` and with `_` (`--top-k` and `--top_k`, as Flex Template parameters are
written), also through `PipelineOptions(argv).view_as(QueryOptions)`.

The job option classes are not direct subclasses of `PipelineOptions`, so they are not added
to every Beam pipeline's parser in the process (Beam collects the direct subclasses only): a
user's own pipeline with an `--input` option is unaffected.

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

__all__ = ["main", "build_parser", "JobOptions", "IndexOptions", "QueryOptions", "EvaluateOptions",
           "FitWeightsOptions", "SampleOptions", "JOBS", "UsageError"]

PROG = "mocap-retrieval"


class UsageError(Exception):
    """A mistake in the command line or its inputs: one line on stderr, exit status 2."""


# ---------------------------------------------------------------------------------------------
# Option declarations: one class per job.


def _alternate(opt: str) -> str | None:
    """'--top-k' <-> '--top_k' (None for options without either)."""
    body = opt[2:]
    if "-" in body:
        return "--" + body.replace("-", "_")
    if "_" in body:
        return "--" + body.replace("_", "-")
    return None


class _BothSpellings:
    """A parser (or argument group) whose add_argument also accepts the other spelling of each
    long option; the help shows the first spelling only."""

    def __init__(self, parser):
        self._parser = parser

    def add_argument(self, *names, **kwargs):
        names = list(names)
        aliases = []
        for n in list(names):
            alt = _alternate(n) if n.startswith("--") else None
            if alt and alt not in names:
                names.append(alt)
                aliases.append(alt)
        action = self._parser.add_argument(*names, **kwargs)
        action.spelling_aliases = tuple(aliases)
        return action

    def add_argument_group(self, *args, **kwargs):
        return _BothSpellings(self._parser.add_argument_group(*args, **kwargs))

    def add_mutually_exclusive_group(self, *args, **kwargs):
        return _BothSpellings(self._parser.add_mutually_exclusive_group(*args, **kwargs))

    def __getattr__(self, name):
        return getattr(self._parser, name)


class JobOptions(PipelineOptions):
    """Base of the per-job option classes (declares no options itself).

    A subclass sets `command` and `help` and adds its options in `_add_argparse_args`; every
    long option is accepted in both spellings (`--top-k`, `--top_k`)."""

    command: str = ""
    help: str = ""
    description: str = ""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        own = cls.__dict__.get("_add_argparse_args")
        if own is not None:
            declare = own.__func__

            def _add_argparse_args(c, parser, _declare=declare):
                _declare(c, parser if isinstance(parser, _BothSpellings) else _BothSpellings(parser))

            cls._add_argparse_args = classmethod(_add_argparse_args)

    @classmethod
    def _add_argparse_args(cls, parser) -> None:
        pass


BVH_UNITS = ["auto", "m", "cm", "mm", "inch", "cmu"]


def _add_limits(parser) -> None:
    from mocap_retrieval.transforms.motion import Limits

    d = Limits()
    g = parser.add_argument_group("input limits (bad or hostile input becomes an error row, never a crash)")
    g.add_argument("--max-file-bytes", type=int, default=d.max_file_bytes, help="one file or archive member (default %(default)s)")
    g.add_argument("--max-frames", type=int, default=d.max_frames, help="default %(default)s")
    g.add_argument("--max-joints", type=int, default=d.max_joints, help="joints or markers (default %(default)s)")
    g.add_argument("--max-archive-members", type=int, default=d.max_archive_members, help="default %(default)s")
    g.add_argument("--max-decompressed-bytes", type=int, default=d.max_decompressed_bytes, help="per archive (default %(default)s)")
    g.add_argument("--max-compression-ratio", type=float, default=d.max_compression_ratio, help="per archive member (default %(default)s)")


def _add_verbose(parser, json_summary: bool = True) -> None:
    parser.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="log progress details; show the traceback of a failure")
    if json_summary:
        parser.add_argument("--json", action="store_true", help="print the job's summary as JSON on stdout instead of the readable tables")


class IndexOptions(JobOptions):
    command = "index"
    help = "MoCap files -> Parquet signature table (+ error table)"

    @classmethod
    def _add_argparse_args(cls, parser):
        parser.add_argument("--input", action="append", required=True, metavar="GLOB", help="file pattern on any Beam filesystem; repeatable")
        parser.add_argument("--output", required=True, metavar="DIR")
        parser.add_argument("--labels", metavar="CSV", help="CSV with columns path,label[,performer][,source]; matched by file name")
        parser.add_argument("--incremental", action="store_true", help="reuse rows of unchanged files from the table in DIR")
        parser.add_argument("--bvh-units", default="auto", choices=BVH_UNITS, help="BVH declares no units (default: %(default)s, see README)")
        parser.add_argument("--amc-fps", type=float, default=None, help="frame rate of AMC files (default: from a _<fps>.amc suffix, else 120)")
        parser.add_argument("--indexed-at", default=None, help="ISO time to write as time_indexed (default: now)")
        parser.add_argument("--num-shards", type=int, default=0, help="output shards (0 = runner decides)")
        parser.add_argument("--metric", default="auto", choices=["auto", "none"], help="learned metric from --labels (auto: when they cover enough classes; see README)")
        g = parser.add_argument_group("nightly job safety (README: Nightly job safety)")
        g.add_argument("--allow-empty", action="store_true", help="an --input pattern that matches nothing is not an error")
        g.add_argument("--max-delete-fraction", type=float, default=0.2, metavar="F", help="a run onto an existing table (--incremental or not) refuses to drop more than this share of its rows (default %(default)s)")
        g.add_argument("--prune", action="store_true", help="confirm a run that drops more than --max-delete-fraction of the existing table's rows")
        g.add_argument("--keep-generations", type=int, default=1, metavar="N", help="previous generations kept for readers and rollback (default %(default)s)")
        _add_limits(parser)
        _add_verbose(parser)
        from .watch import add_watch_options  # --watch ... (README: Streaming)

        add_watch_options(parser, pubsub=True)


def _add_query_args(parser, evaluate: bool) -> None:
    parser.add_argument("--index", required=True, metavar="DIR", help="a directory written by `index`")
    parser.add_argument("--queries", action="append", required=True, metavar="GLOB", help="query file pattern; repeatable")
    parser.add_argument("--output", required=True, metavar="DIR")
    if not evaluate:
        from mocap_retrieval.transforms.coarse import DEFAULT_SHORTLIST

        parser.add_argument("--top-k", type=int, default=10, metavar="K", help="results per query (0 = all; default %(default)s)")
        parser.add_argument("--shortlist", type=int, nargs="?", const=DEFAULT_SHORTLIST, default=None, metavar="K",
                            help="coarse stage: exact distances only on the K clips (per shard) nearest by the coarse vectors "
                                 f"(K omitted: {DEFAULT_SHORTLIST}); default: exact search on every clip")
    parser.add_argument("--config", default="default", choices=["default", "paper"], help="retrieval configuration (default: %(default)s)")
    parser.add_argument("--weights", metavar="FILE", help="feature weights JSON from `fit-weights`")
    parser.add_argument("--metric", default="auto", choices=["auto", "none"], help="auto: the index's learned metric when it has one; none: without it")
    parser.add_argument("--labels", metavar="CSV", required=evaluate, help="labels CSV for the queries (path,label[,performer][,source])")
    parser.add_argument("--exclude-self", action="store_true", help="drop index clips with the query's content or path")
    parser.add_argument("--exclude-same-performer", action="store_true", help="drop index clips of the query's performer (labels CSV column performer)")
    parser.add_argument("--shard-size", type=int, default=20_000, metavar="N", help="most clips a worker scores at once; larger indexes are sharded (default %(default)s)")
    parser.add_argument("--bvh-units", default="auto", choices=BVH_UNITS)
    parser.add_argument("--amc-fps", type=float, default=None)
    parser.add_argument("--num-shards", type=int, default=0, help="output shards (0 = runner decides)")
    parser.add_argument("--model-dir", metavar="DIR", help="pose/lifter models (default: $MOCAP_RETRIEVAL_MODEL_DIR, ../shared/models, or the user cache filled by `models fetch`)")
    parser.add_argument("--export-skeletons", metavar="DIR", help="write each video/keypoint reconstruction as BVH here")
    _add_limits(parser)
    _add_verbose(parser)
    if not evaluate:
        from .watch import add_watch_options  # --watch ... (README: Streaming)

        add_watch_options(parser)


class QueryOptions(JobOptions):
    command = "query"
    help = "rank index clips for query files (MoCap files, videos, 2D keypoints)"

    @classmethod
    def _add_argparse_args(cls, parser):
        _add_query_args(parser, evaluate=False)


class EvaluateOptions(JobOptions):
    command = "evaluate"
    help = "rank the whole index for labelled queries; writes metrics.json and report.html"

    @classmethod
    def _add_argparse_args(cls, parser):
        _add_query_args(parser, evaluate=True)


class FitWeightsOptions(JobOptions):
    command = "fit-weights"
    help = "learn the 22 feature weights on labelled index clips (leave-one-performer-out MAP)"

    @classmethod
    def _add_argparse_args(cls, parser):
        parser.add_argument("--index", required=True, metavar="DIR")
        parser.add_argument("--labels", required=True, metavar="CSV", help="labels CSV with label and performer columns")
        parser.add_argument("--output", required=True, metavar="FILE", help="weights JSON")
        parser.add_argument("--config", default="default", choices=["default", "paper"])
        _add_verbose(parser)


class SampleOptions(JobOptions):
    command = "sample"
    help = "the main job end to end on public sample data (fetched from PyPI) and ../shared when present"

    @classmethod
    def _add_argparse_args(cls, parser):
        parser.add_argument("--workdir", default="sample-run", metavar="DIR", help="everything is written here (default: %(default)s)")
        parser.add_argument("--shared", default=None, metavar="DIR", help="the shared data folder (default: ../shared when it exists)")
        parser.add_argument("--no-shared", action="store_true", help="use only the registry sample data")
        _add_verbose(parser, json_summary=False)


JOBS: dict[str, type[JobOptions]] = {c.command: c for c in (IndexOptions, QueryOptions, EvaluateOptions, FitWeightsOptions, SampleOptions)}
BEAM_JOBS = {"index", "query", "evaluate", "sample"}  # the others take no Beam pipeline options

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

    def error(self, message):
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
    mf = _BothSpellings(msub.add_parser("fetch", help="download BlazePose from the official mediapipe wheel on PyPI and convert it to ONNX"))
    mf.add_argument("--cache-dir", default=None, help="default: the user cache (~/.cache/mocap-retrieval/models)")
    mf.add_argument("--method", default="onnx", choices=["onnx", "tflite"], help="onnx: tf2onnx in a throw-away venv (default); tflite: run the .tflite with OpenCV")
    mf.add_argument("--force", action="store_true")
    _add_verbose(mf, json_summary=False)
    _add_verbose(_BothSpellings(msub.add_parser("where", help="print the model directory queries would use")), json_summary=False)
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


def _limits(args):
    from mocap_retrieval.transforms.motion import Limits

    return Limits(
        max_file_bytes=args.max_file_bytes,
        max_frames=args.max_frames,
        max_joints=args.max_joints,
        max_archive_members=args.max_archive_members,
        max_decompressed_bytes=args.max_decompressed_bytes,
        max_compression_ratio=args.max_compression_ratio,
    )


def _reader_options(args) -> dict:
    opts = {"bvh_units": args.bvh_units}
    if getattr(args, "amc_fps", None):
        opts["amc_fps"] = args.amc_fps
    return opts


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


def _matched_files(pattern: str) -> list[str]:
    from apache_beam.io.filesystems import FileSystems

    try:
        found = FileSystems.match([pattern])[0].metadata_list
    except Exception:
        return []
    return [m.path for m in found if not m.path.endswith("/")]


def check_patterns(option: str, patterns: list[str]) -> list[str]:
    """The patterns together must match at least one file (a pattern that matches nothing while
    others do gets a warning line); returns the matched files."""
    import os

    files, empty = [], []
    for pattern in patterns:
        if _is_local(pattern) and os.path.isdir(pattern):
            raise UsageError(f"{option} {pattern} is a directory; give a file pattern such as '{os.path.join(pattern, '**')}'")
        got = _matched_files(pattern)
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
        with FileSystems.open(path) as f:
            text = f.read().decode("utf-8-sig")
    except Exception:
        raise UsageError(f"{option} {path}: no such file; give a labels CSV with the columns path,label[,performer][,source]") from None
    try:
        parse_labels(text)
    except ValueError:
        import csv
        import io

        header = next(csv.reader(io.StringIO(text)), [])
        raise UsageError(f"{option} {path} has the columns {','.join(header) or '(none)'}; a labels CSV needs at least the columns path,label") from None


def check_index(option: str, path: str) -> None:
    from . import tables

    if _is_local(path):
        import os

        if not os.path.isdir(path):
            raise UsageError(f"{option} {path}: no such directory; build an index first: mocap-retrieval index --input 'DIR/**' --output {path}")
    if not tables.current_files(path, "signatures"):
        raise UsageError(f"{option} {path} holds no signature table; build it with: mocap-retrieval index --input 'DIR/**' --output {path}")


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
    if args.model_dir and not _is_local(args.model_dir):
        return
    from mocap_retrieval.transforms.video.models import default_model_dir, landmark_model_path

    try:
        landmark_model_path(args.model_dir)
    except Exception:
        where = args.model_dir or default_model_dir()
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
            limits=_limits(args),
            reader_options=_reader_options(args),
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
        from mocap_retrieval.transforms.index import InputMatchError

        from .tables import TableError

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
            limits=_limits(args),
            reader_options=_reader_options(args),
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

    from . import tables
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
