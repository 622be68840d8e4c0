"""deploy/: manifests parse, images install the package as the README does, the Flex Template
metadata names exactly the CLI's options, and every command written down is one the CLI accepts."""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import re
import shlex
from pathlib import Path

import pytest
import yaml

from mocap_retrieval.pipelines.cli import build_parser

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
MANIFESTS = sorted(p for p in DEPLOY.rglob("*") if p.suffix in (".yaml", ".yml"))
METADATA = sorted((DEPLOY / "dataflow").glob("*-metadata.json"))


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that rejects a mapping with a key twice (PyYAML keeps the last one silently)."""


def _no_duplicates(loader, node, deep=False):
    keys = [loader.construct_object(k, deep=deep) for k, _ in node.value]
    dup = sorted({k for k in keys if keys.count(k) > 1}, key=str)
    if dup:
        raise yaml.constructor.ConstructorError(None, None, f"duplicate keys {dup}", node.start_mark)
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _no_duplicates)


def _docs(path: Path) -> list[dict]:
    return [d for d in yaml.load_all(path.read_text(), Loader=_UniqueKeyLoader) if d is not None]


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def _long_options(sp: argparse.ArgumentParser) -> set[str]:
    return {o for a in sp._actions if not isinstance(a, argparse._HelpAction) for o in a.option_strings if o.startswith("--")}


def _assert_cli_accepts(argv: list[str], where: str) -> argparse.Namespace:
    """The CLI parses argv (mocap-retrieval dropped); leftovers must look like Beam options."""
    assert argv and argv[0] == "mocap-retrieval", where
    try:
        args, rest = build_parser().parse_known_args(argv[1:])
    except SystemExit as exc:
        raise AssertionError(f"{where}: the CLI rejects {argv}") from exc
    unknown = _beam_options_parser().parse_known_args(rest)[1]
    assert not unknown, f"{where}: neither CLI nor Beam pipeline options: {unknown}"
    return args


def _beam_options_parser() -> argparse.ArgumentParser:
    """Every Beam pipeline option (as PipelineOptions.get_all_options builds it), DaskOptions included."""
    from apache_beam.options.pipeline_options import PipelineOptions, _BeamArgumentParser

    try:
        import apache_beam.runners.dask.dask_runner  # noqa: F401  (registers DaskOptions)
    except ImportError:
        pass
    parser = _BeamArgumentParser(allow_abbrev=False)
    for cls in {str(c): c for c in PipelineOptions.__subclasses__()}.values():
        cls._add_argparse_args(parser)
    return parser


# ---------------------------------------------------------------------------------------------


def test_there_are_manifests():
    names = {p.relative_to(DEPLOY).as_posix() for p in MANIFESTS}
    assert {"k8s/cronjob-nightly-index.yaml", "flink/flink-cluster.yaml", "dask/dask-cluster.yaml"} <= names


@pytest.mark.parametrize("path", MANIFESTS, ids=lambda p: p.relative_to(DEPLOY).as_posix())
def test_manifest_parses_as_kubernetes_objects(path):
    docs = _docs(path)
    assert docs, f"{path}: empty"
    for d in docs:
        assert isinstance(d, dict)
        assert d.get("apiVersion") and d.get("kind"), f"{path}: object without apiVersion/kind"
        assert isinstance(d.get("metadata"), dict) and d["metadata"].get("name"), f"{path}: {d['kind']} without metadata.name"
        if d["kind"] != "Namespace":
            assert d["metadata"].get("namespace") == "mocap", f"{path}: {d['kind']} outside namespace mocap"


def _containers(obj) -> list[dict]:
    """Every container spec anywhere in a (possibly nested) k8s object."""
    found = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k in ("containers", "initContainers") and isinstance(v, list):
                found += [c for c in v if isinstance(c, dict)]
            found += _containers(v)
    elif isinstance(obj, list):
        for v in obj:
            found += _containers(v)
    return found


def _mocap_commands():
    for path in MANIFESTS:
        for d in _docs(path):
            for c in _containers(d):
                cmd = list(c.get("command") or []) + list(c.get("args") or [])
                if cmd[:1] == ["mocap-retrieval"]:
                    yield path, d, cmd


def test_manifest_commands_are_accepted_by_the_cli():
    seen = 0
    for path, d, cmd in _mocap_commands():
        _assert_cli_accepts(cmd, f"{path.name} {d['kind']}")
        seen += 1
    assert seen >= 3  # CronJob, Dask job, Flink job


def test_cronjob_runs_the_incremental_index():
    (cron,) = [d for d in _docs(DEPLOY / "k8s" / "cronjob-nightly-index.yaml") if d["kind"] == "CronJob"]
    assert cron["spec"]["concurrencyPolicy"] == "Forbid"
    (c,) = cron["spec"]["jobTemplate"]["spec"]["template"]["spec"]["containers"]
    args = _assert_cli_accepts(c["command"], "cronjob")
    assert args.command == "index" and args.incremental


def test_runner_manifests_select_their_runner():
    runners = {}
    for path, _, cmd in _mocap_commands():
        runners[path.parent.name] = [a for a in cmd if a.startswith(("--runner", "--dask_client_address", "--environment_type", "--environment_config"))]
    assert "--runner=apache_beam.runners.dask.dask_runner.DaskRunner" in runners["dask"]
    assert any(a.startswith("--dask_client_address=tcp://mocap-dask-scheduler:") for a in runners["dask"])
    assert {"--runner=PortableRunner", "--environment_type=EXTERNAL", "--environment_config=localhost:50000"} <= set(runners["flink"])
    (fd,) = [d for d in _docs(DEPLOY / "flink" / "flink-cluster.yaml") if d["kind"] == "FlinkDeployment"]
    pool = [c for c in _containers(fd["spec"]["taskManager"]) if c["name"] == "beam-worker-pool"]
    assert pool and pool[0]["args"] == ["--worker_pool"]


# ---------------------------------------------------------------------------------------------
# Images


def _readme_install_line() -> str:
    text = (REPO / "README.md").read_text()
    m = re.search(r"pip install (?:-q )?'?(\.)(\[test\])?'?", text)
    assert m, "the README no longer says how to install the package"
    return m.group(0)


@pytest.mark.parametrize("dockerfile", ["Dockerfile", "dataflow/Dockerfile"])
def test_dockerfile_installs_the_package_like_the_readme(dockerfile):
    _readme_install_line()  # the README installs from the checkout with `pip install .`
    text = (DEPLOY / dockerfile).read_text()
    runs = " ".join(line for line in re.sub(r"\\\n", " ", text).splitlines() if line.startswith("RUN "))
    assert re.search(r"pip install( -[-\w]+(?: \S+)?)* \.( |$)", runs), f"{dockerfile}: no `pip install .`"
    assert "COPY . ." in text


def test_runtime_image_is_the_beam_sdk_image_with_the_model():
    text = (DEPLOY / "Dockerfile").read_text()
    stages = re.findall(r"^FROM (\S+)", text, re.M)
    assert len(stages) >= 2, "multi-stage: models stage + runtime stage"
    assert "ARG BEAM_SDK_IMAGE=apache/beam_python3.11_sdk:2.78.0" in text and stages[-1] == "${BEAM_SDK_IMAGE}"
    assert "mocap-retrieval models fetch --cache-dir /models" in text
    assert "COPY --from=models /models /models" in text
    assert "ENV MOCAP_RETRIEVAL_MODEL_DIR=/models" in text
    assert not re.search(r"^ENTRYPOINT", text, re.M)  # Beam's boot entrypoint must stay (SDK container, worker pool)


def test_flex_template_dockerfile():
    text = (DEPLOY / "dataflow" / "Dockerfile").read_text()
    assert re.search(r"^FROM gcr.io/dataflow-templates-base/python311-template-launcher-base", text, re.M)
    assert "ENV FLEX_TEMPLATE_PYTHON_PY_FILE=/template/launcher.py" in text
    assert "deploy/dataflow/launcher.py /template/launcher.py" in text
    assert "apache-beam[gcp]==2.78.0" in text


# ---------------------------------------------------------------------------------------------
# Flex Template metadata == CLI options


def _load_launcher():
    spec = importlib.util.spec_from_file_location("mocap_flex_launcher", DEPLOY / "dataflow" / "launcher.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_there_is_metadata_for_index_and_query():
    assert {p.name for p in METADATA} >= {"index-metadata.json", "query-metadata.json"}


@pytest.mark.parametrize("path", METADATA, ids=lambda p: p.name)
def test_flex_metadata_names_exactly_the_cli_options(path):
    command = path.name[: -len("-metadata.json")]
    subparsers = _subparsers()
    if command not in subparsers:
        pytest.skip(f"the CLI has no `{command}` subcommand yet")
    meta = json.loads(path.read_text())
    assert meta["name"] and isinstance(meta["parameters"], list)
    names = [p["name"] for p in meta["parameters"]]
    assert len(names) == len(set(names)), "a parameter twice"
    for p in meta["parameters"]:
        assert re.fullmatch(r"[a-z][a-z0-9_]*", p["name"]), p["name"]
        assert p["label"] and p["helpText"] and isinstance(p.get("isOptional", False), bool), p
        for r in p.get("regexes", []):
            re.compile(r)
    sp = subparsers[command]
    cli = {o[2:].replace("-", "_") for o in _long_options(sp)}
    assert set(names) == cli, f"only in metadata: {sorted(set(names) - cli)}; only in the CLI: {sorted(cli - set(names))} (regenerate: python deploy/dataflow/make_metadata.py {command})"
    required = {a.option_strings[-1][2:].replace("-", "_") for a in sp._actions if a.required and a.option_strings}
    assert {p["name"] for p in meta["parameters"] if not p.get("isOptional", False)} == required


def test_flex_launcher_turns_parameters_into_cli_arguments():
    launcher = _load_launcher()
    argv = launcher.build_argv(
        ["--input=gs://b/a/**,gs://b/b/**", "--output=gs://b/index", "--incremental=true", "--num_shards=4",
         "--project=p", "--region=r", "--temp_location=gs://b/tmp"],
        environ={"MOCAP_RETRIEVAL_COMMAND": "index", "MOCAP_RETRIEVAL_SDK_IMAGE": "img:1"},
    )  # fmt: skip
    assert argv == [
        "index", "--input=gs://b/a/**", "--input=gs://b/b/**", "--output=gs://b/index", "--incremental", "--num-shards=4",
        "--project=p", "--region=r", "--temp_location=gs://b/tmp", "--runner=DataflowRunner", "--sdk_container_image=img:1",
    ]  # fmt: skip
    args = _assert_cli_accepts(["mocap-retrieval", *argv], "launcher")
    assert args.input == ["gs://b/a/**", "gs://b/b/**"] and args.incremental and args.num_shards == 4
    off = launcher.build_argv(["--input=x", "--output=y", "--incremental=false"], environ={})
    assert "--incremental" not in off
    if "query" in _subparsers():
        q = launcher.build_argv(["--index=i", "--queries=gs://v/**", "--output=o", "--top_k=5", "--exclude_self=true"], environ={"MOCAP_RETRIEVAL_COMMAND": "query"})
        args = _assert_cli_accepts(["mocap-retrieval", *q], "launcher query")
        assert args.top_k == 5 and args.exclude_self and args.queries == ["gs://v/**"]


# ---------------------------------------------------------------------------------------------
# Airflow DAG (parsed, not imported: Airflow is not installed here)


def test_airflow_dag_parses_and_runs_the_incremental_index():
    path = DEPLOY / "airflow" / "mocap_nightly_index.py"
    tree = ast.parse(path.read_text(), filename=str(path))
    consts = {t.id: node.value for node in tree.body if isinstance(node, ast.Assign) for t in node.targets if isinstance(t, ast.Name)}
    command = ast.literal_eval(consts["INDEX_COMMAND"])
    args = _assert_cli_accepts(command, "airflow DAG")
    assert args.command == "index" and args.incremental
    dag_calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "DAG"]
    assert dag_calls, "no DAG(...)"
    kw = {k.arg: k.value for k in dag_calls[0].keywords}
    assert ast.literal_eval(kw["dag_id"]) == "mocap_nightly_index" and ast.literal_eval(kw["max_active_runs"]) == 1
    pods = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "KubernetesPodOperator"]
    assert pods and {"cmds", "arguments", "image"} <= {k.arg for k in pods[0].keywords}
    # the DAG runs the same command as the CronJob
    (cron,) = [d for d in _docs(DEPLOY / "k8s" / "cronjob-nightly-index.yaml") if d["kind"] == "CronJob"]
    assert command == cron["spec"]["jobTemplate"]["spec"]["template"]["spec"]["containers"][0]["command"]


# ---------------------------------------------------------------------------------------------
# The README's commands


def _readme_commands() -> list[list[str]]:
    text = (DEPLOY / "README.md").read_text()
    out = []
    for line in text.splitlines():
        line = line.strip().strip("`")
        if line.startswith("mocap-retrieval ") and " --" in line and "[" not in line:  # not the synopsis
            out.append(shlex.split(line))
    return out


def test_readme_commands_are_accepted_by_the_cli():
    commands = _readme_commands()
    subcommands = {c[1] for c in commands}
    assert {"index", "query"} <= subcommands
    checked = 0
    for cmd in commands:
        if cmd[1] not in _subparsers():
            continue  # e.g. `query` before the lead lands it
        _assert_cli_accepts([c for c in cmd if not c.startswith("$")], "deploy/README.md")  # $DF: Beam options
        checked += 1
    assert checked >= 4


def test_readme_has_runner_notes():
    text = (DEPLOY / "README.md").read_text()
    assert "## Runner notes" in text
    for what in ("last applied transform", "Tagged outputs", "Read", "Windows", "Reshuffle", "--dask_client_address"):
        assert what in text, what
