"""Writes deploy/dataflow/<command>-metadata.json from the CLI parser (run after changing the
CLI's options; tests/test_deploy.py fails until the metadata names exactly the CLI's options).

    python deploy/dataflow/make_metadata.py index query
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from launcher import cli_options  # noqa: E402

DESCRIPTIONS = {
    "index": ("mocap-retrieval index", "MoCap files -> Parquet signature table + error table (optionally incremental)."),
    "query": ("mocap-retrieval query", "Rank index clips for query files (MoCap files or videos) -> Parquet results table + error table."),
}


HELP = {  # for options that have no help text in the CLI
    "--output": "output directory (any Beam filesystem: gs://, s3://, a mounted path); tables are committed there",
    "--index": "index directory written by `mocap-retrieval index`",
    "--bvh-units": "units of BVH files (BVH declares none)",
    "--amc-fps": "frame rate of AMC files",
}


def _regexes(action: argparse.Action) -> list[str]:
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        return ["^(true|false)$"]
    if action.choices:
        return ["^(" + "|".join(str(c) for c in action.choices) + ")$"]
    if action.type is int:
        return ["^[0-9]+$"]
    if action.type is float:
        return ["^[0-9]+([.][0-9]+)?([eE][-+]?[0-9]+)?$"]
    return []


def metadata(command: str) -> dict:
    name, description = DESCRIPTIONS.get(command, (f"mocap-retrieval {command}", ""))
    params = []
    seen = set()
    for opt, action in cli_options(command).items():
        if id(action) in seen:  # the same option in its other spelling (--top-k / --top_k)
            continue
        seen.add(id(action))
        help_text = (action.help or "") % {"default": action.default} if action.help else HELP.get(opt, "")
        if isinstance(action, argparse._AppendAction):
            help_text += " (here: a comma-separated list)"
        if isinstance(action, argparse._StoreTrueAction):
            help_text += " (true or false)"
        entry = {
            "name": opt[2:].replace("-", "_"),
            "label": opt[2:].replace("-", " ").capitalize(),
            "helpText": help_text.strip() or f"the CLI's {opt}",
            "isOptional": not action.required,
        }
        if r := _regexes(action):
            entry["regexes"] = r
        params.append(entry)
    return {"name": name, "description": description, "parameters": params}


if __name__ == "__main__":
    for command in sys.argv[1:] or ["index"]:
        path = HERE / f"{command}-metadata.json"
        path.write_text(json.dumps(metadata(command), indent=2) + "\n")
        print(path)
