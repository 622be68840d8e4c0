"""The pipeline object every job runs in (one place that picks the local runner)."""

from __future__ import annotations

import apache_beam as beam
from apache_beam.options.pipeline_options import PipelineOptions, StandardOptions
from apache_beam.runners.direct.direct_runner import SwitchingDirectRunner

__all__ = ["make_pipeline"]

_DIRECT_NAMES = (None, "", "DirectRunner", "direct", "SwitchingDirectRunner")


class _DirectRunnerWithoutPrism(SwitchingDirectRunner):
    """Beam's DirectRunner without its first try on the Prism runner.

    Prism needs a binary that Beam downloads from GitHub at run time (we download nothing at
    run time; offline the try fails and Beam falls back to the FnApiRunner), and the failed try
    leaves its loopback gRPC worker pool running: native threads alive at exit, the kind of
    thread that makes a process abort in teardown (exit 134). The rest is the DirectRunner as is
    (FnApiRunner, `--direct_running_mode`, `--direct_num_workers`).
    """

    # The flag by which SwitchingDirectRunner skips Prism (its only use in Beam 2.6x-2.7x).
    _is_interactive = True


def make_pipeline(options: PipelineOptions) -> beam.Pipeline:
    """A `beam.Pipeline` for `options`; the DirectRunner (the default) runs without Prism."""
    runner = options.view_as(StandardOptions).runner
    if runner in _DIRECT_NAMES:
        return beam.Pipeline(runner=_DirectRunnerWithoutPrism(), options=options)
    return beam.Pipeline(options=options)
