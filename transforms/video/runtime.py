"""The onnxruntime session helper shared by the pose model and the lifter (Beam-free)."""

from __future__ import annotations

__all__ = ["onnx_session"]


def onnx_session(path, intra_op_threads: int = 1):
    """An onnxruntime CPU session; one intra-op thread is faster than two for these small models.

    Args:
      path: the ``.onnx`` file (a local path).
      intra_op_threads: threads inside one inference call.
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(intra_op_threads)
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
