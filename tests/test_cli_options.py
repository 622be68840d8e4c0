"""Command-line options: one declaration per job (a PipelineOptions subclass) that the CLI,
Beam's own parser (`view_as`) and the Flex Template launcher all read; unknown options are errors."""

from __future__ import annotations

import re

import numpy as np
import pytest
from apache_beam.options.pipeline_options import PipelineOptions

from conftest import random_walk_clip
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.cli import JOBS, IndexOptions, QueryOptions, build_parser, main, split_beam_args, UsageError


def _query_args(*extra):
    return build_parser().parse_known_args(["query", "--index", "i", "--queries", "q", "--output", "o", *extra])


@pytest.mark.parametrize("spelling", [["--top-k", "3"], ["--top_k", "3"], ["--top-k=3"], ["--top_k=3"]])
def test_both_spellings_are_one_option(spelling):
    args, rest = _query_args(*spelling)
    assert args.top_k == 3 and rest == []


def test_beams_parser_reads_the_job_options():
    o = PipelineOptions(["--index", "i", "--queries", "q", "--output", "o", "--top_k", "3", "--exclude-self", "--runner", "DirectRunner"])
    q = o.view_as(QueryOptions)
    assert (q.top_k, q.queries, q.exclude_self, q.config) == (3, ["q"], True, "default")
    assert o.get_all_options()["runner"] == "DirectRunner"


def test_job_options_do_not_leak_into_other_pipelines():
    # Not direct PipelineOptions subclasses: a user's own pipeline options parser never sees --input/--index.
    assert not {IndexOptions, QueryOptions} & set(PipelineOptions.__subclasses__())
    assert "index" not in PipelineOptions(["--index", "x"]).get_all_options()


def test_every_job_has_help(capsys):
    for command in JOBS:
        with pytest.raises(SystemExit) as e:
            build_parser().parse_args([command, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert out.startswith(f"usage: mocap-retrieval {command}") and "'_' for '-'" in out
        assert not re.search(r", --[a-z]+_", out.split("Every option")[0]), out  # the help names one spelling of each option


def test_beam_options_pass_through_and_others_do_not():
    assert split_beam_args("index", ["--runner", "DirectRunner", "--direct_num_workers=2"]) == ["--runner", "DirectRunner", "--direct_num_workers=2"]
    with pytest.raises(UsageError, match=r"unknown option --topk; did you mean --top-k\?"):
        split_beam_args("query", ["--topk", "3"], build_parser()._subparsers._group_actions[0].choices["query"])
    with pytest.raises(UsageError, match="runs no pipeline"):
        split_beam_args("fit-weights", ["--runner=DirectRunner"])


def test_unknown_option_is_an_error_before_any_work(tmp_path, capsys):
    rc = main(["index", "--input", str(tmp_path / "*.npy"), "--output", str(tmp_path / "out"), "--num_shard", "2"])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown option --num_shard; did you mean --num-shards?" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_misspelt_required_option_is_named_not_reported_missing(tmp_path, capsys):
    for spelling in (["--ouput", str(tmp_path / "out")], [f"--ouput={tmp_path / 'out'}"]):
        rc = main(["index", "--input", str(tmp_path / "*.npy"), *spelling])
        err = capsys.readouterr().err
        assert rc == 2 and "unknown option --ouput; did you mean --output?" in err and "required" not in err, err
    # a truly missing option is still reported as missing, Beam options beside it are not blamed
    rc = main(["index", "--input", str(tmp_path / "*.npy"), "--runner", "DirectRunner"])
    err = capsys.readouterr().err
    assert rc == 2 and "the following arguments are required: --output" in err, err
    assert not (tmp_path / "out").exists()


def test_top_k_with_underscore_is_applied(tmp_path, capsys):
    d = tmp_path / "clips"
    d.mkdir()
    for i in range(6):
        np.save(d / f"c{i}.npy", random_walk_clip(frames=60, joints=8, seed=i))
    assert main(["index", "--input", str(d / "*.npy"), "--output", str(tmp_path / "idx")]) == 0
    assert main(["query", "--index", str(tmp_path / "idx"), "--queries", str(d / "c0.npy"), "--output", str(tmp_path / "q"), "--top_k", "3"]) == 0
    rows = tables.read_table(str(tmp_path / "q"), "results").to_pylist()
    assert sorted(r["rank"] for r in rows) == [1, 2, 3]
    assert "Discarding unparseable" not in capsys.readouterr().err
