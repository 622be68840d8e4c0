"""Models read from any Beam filesystem (`--model-dir gs://...`): a fake remote filesystem here."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from apache_beam.io.filesystem import FileMetadata
from apache_beam.io.localfilesystem import LocalFileSystem

from mocap_retrieval.transforms.video import models

SHARED_MODELS = Path(__file__).resolve().parents[1].parent / "shared" / "models"


class _FakeRemoteFileSystem(LocalFileSystem):
    """`mrtest://x/y` is `ROOT/x/y`: a filesystem Beam finds by its scheme, like gs:// or s3://."""

    ROOT = "/nonexistent"

    @classmethod
    def scheme(cls):
        return "mrtest"

    def _local(self, url: str) -> str:
        return os.path.join(self.ROOT, url[len("mrtest://"):])

    def exists(self, path):
        return os.path.exists(self._local(path))

    def metadata(self, path):
        st = os.stat(self._local(path))
        return FileMetadata(path, st.st_size, st.st_mtime)

    def _list(self, dir_or_prefix):
        root = self._local(dir_or_prefix)
        for name in os.listdir(root) if os.path.isdir(root) else ():
            yield self.metadata(dir_or_prefix.rstrip("/") + "/" + name)

    def open(self, path, mime_type="application/octet-stream", compression_type=None):
        return open(self._local(path), "rb")


@pytest.fixture
def remote(tmp_path, monkeypatch):
    """A remote model dir `mrtest://models` and an empty model cache."""
    root = tmp_path / "remote"
    (root / "models" / "blazepose").mkdir(parents=True)
    monkeypatch.setattr(_FakeRemoteFileSystem, "ROOT", str(root))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv(models.ENV_VAR, raising=False)
    return root / "models"


def test_remote_dir_is_copied_once_and_kept_in_step(remote):
    onnx = remote / models.LANDMARK_FULL
    onnx.write_bytes(b"model-v1")
    path = models.landmark_model_path("mrtest://models")
    assert path.read_bytes() == b"model-v1"
    assert str(path).startswith(str(models.user_cache_dir())), "the copy lives in the model cache"
    assert models.default_model_dir("mrtest://models/") == "mrtest://models"

    stamp = path.stat().st_mtime_ns
    assert models.landmark_model_path("mrtest://models") == path
    assert path.stat().st_mtime_ns == stamp, "an unchanged remote file is not copied again"

    onnx.write_bytes(b"model-v2 longer")
    assert models.landmark_model_path("mrtest://models").read_bytes() == b"model-v2 longer"

    onnx.unlink()
    with pytest.raises(models.ModelNotFound, match="mrtest://models"):
        models.landmark_model_path("mrtest://models")
    assert not path.exists(), "a model gone remotely is not served from a stale copy"


def test_remote_lifter_and_missing_dir(remote):
    with pytest.raises(models.ModelNotFound, match=r"mrtest://models/lifter/"):
        models.lifter_model_path("mrtest://models")
    (remote / "lifter").mkdir()
    (remote / models.LIFTER).write_bytes(b"lifter")
    assert models.lifter_model_path("mrtest://models").read_bytes() == b"lifter"
    with pytest.raises(models.ModelNotFound, match="mrtest://elsewhere"):
        models.landmark_model_path("mrtest://elsewhere")


def test_unknown_scheme_is_a_clear_error(remote):
    with pytest.raises(models.ModelNotFound, match="cannot read the model directory"):
        models.landmark_model_path("nosuchfs://bucket/models")


def test_env_var_may_name_a_remote_dir(remote, monkeypatch):
    (remote / models.LANDMARK_FULL).write_bytes(b"m")
    monkeypatch.setenv(models.ENV_VAR, "mrtest://models")
    assert models.landmark_model_path().read_bytes() == b"m"


@pytest.mark.skipif(not (SHARED_MODELS / models.LANDMARK_FULL).is_file(),
                    reason="needs ../shared/models (the BlazePose ONNX model)")
def test_real_model_from_remote_dir_infers_like_local(remote):
    from mocap_retrieval.transforms.video.pose import load_landmark_model

    (remote / models.LANDMARK_FULL).write_bytes((SHARED_MODELS / models.LANDMARK_FULL).read_bytes())
    crop = np.random.default_rng(0).uniform(0, 1, (256, 256, 3)).astype(np.float32)
    here = load_landmark_model(SHARED_MODELS / models.LANDMARK_FULL).infer(crop)
    there = load_landmark_model(models.landmark_model_path("mrtest://models")).infer(crop)
    for key in here:
        np.testing.assert_array_equal(np.asarray(here[key]), np.asarray(there[key]))


def test_cli_checks_a_remote_model_dir_before_work_starts(remote):
    import argparse

    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.pipelines.cli import UsageError, check_models

    options = PipelineOptions([])
    args = argparse.Namespace(model_dir="mrtest://models")
    with pytest.raises(UsageError, match=r"--model-dir: video queries .* not found in mrtest://models"):
        check_models(args, ["q.mp4"], options)
    (remote / models.LANDMARK_FULL).write_bytes(b"m")
    check_models(args, ["q.mp4"], options)
    assert not (models.user_cache_dir() / "remote").exists(), "the check only looks, it copies nothing"
    with pytest.raises(UsageError, match="--model-dir: cannot read the model directory"):
        check_models(argparse.Namespace(model_dir="nosuchfs://b/models"), ["q.mp4"], options)
