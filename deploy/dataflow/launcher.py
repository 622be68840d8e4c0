"""Dataflow Flex Template entry point (FLEX_TEMPLATE_PYTHON_PY_FILE): template parameters ->
`mocap-retrieval <command> ...`.

The subcommand is fixed per template image: MOCAP_RETRIEVAL_COMMAND (index | query), set by
deploy/dataflow/Dockerfile's COMMAND build argument. Each template parameter is a CLI option
with "_" for "-" (`top_k` -> `--top-k`; see index-metadata.json / query-metadata.json).
Dataflow hands every parameter over as `--name=value`, so:
  * repeatable options (--input, --queries) take a comma-separated list: input=a/**,b/**
  * on/off options (--incremental, --exclude-self) take true | false
Everything else (--project, --region, --temp_location, --staging_location, --job_name,
--sdk_container_image, ...) is a Beam pipeline option and passes through unchanged. When no
--sdk_container_image is given, MOCAP_RETRIEVAL_SDK_IMAGE (build argument SDK_IMAGE) is used.
"""

from __future__ import annotations

import argparse
import os
import sys

TRUE = {"true", "1", "yes", "y", "on"}
FALSE = {"false", "0", "no", "n", "off", ""}


def _subparser(command: str) -> argparse.ArgumentParser:
    from mocap_retrieval.pipelines.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[command]


def cli_options(command: str) -> dict[str, argparse.Action]:
    """{'--top-k': action, ...}: the long options of one subcommand (help excluded)."""
    out = {}
    for action in _subparser(command)._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        for opt in action.option_strings:
            if opt.startswith("--"):
                out[opt] = action
    return out


def translate(command: str, argv: list[str]) -> list[str]:
    """Template-style arguments (`--top_k=5`, `--input=a,b`, `--incremental=true`) -> CLI arguments."""
    options = cli_options(command)
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        i += 1
        if not arg.startswith("--"):
            out.append(arg)
            continue
        name, eq, value = arg.partition("=")
        opt = "--" + name[2:].replace("_", "-")
        action = options.get(opt)
        if action is None:  # a Beam pipeline option: unchanged
            out.append(arg)
            continue
        is_flag = isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction))
        if not eq and not is_flag:  # `--name value`
            if i >= len(argv):
                raise SystemExit(f"{name} needs a value")
            value = argv[i]
            i += 1
        if is_flag:
            v = (value if eq else "true").strip().lower()
            if v not in TRUE | FALSE:
                raise SystemExit(f"{name}: expected true or false, got {value!r}")
            if v in TRUE:
                out.append(opt)
        elif isinstance(action, argparse._AppendAction):
            out.extend(f"{opt}={part.strip()}" for part in value.split(",") if part.strip())
        else:
            out.append(f"{opt}={value}")
    return out


def build_argv(argv: list[str], environ=os.environ) -> list[str]:
    command = environ.get("MOCAP_RETRIEVAL_COMMAND", "index")
    args = translate(command, argv)
    if not any(a.startswith("--runner") for a in args):
        args.append("--runner=DataflowRunner")
    image = environ.get("MOCAP_RETRIEVAL_SDK_IMAGE")
    if image and not any(a.startswith("--sdk_container_image") for a in args):
        args.append(f"--sdk_container_image={image}")
    return [command, *args]


def main(argv: list[str] | None = None) -> int:
    from mocap_retrieval.pipelines.cli import main as cli_main

    return cli_main(build_argv(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
