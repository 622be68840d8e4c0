"""The onnxruntime session helper shared by the pose model and the lifter (Beam-free).

Pruning (`prune_onnx`): onnxruntime runs every node of a graph whatever outputs a call asks for,
so a model whose unused heads are costly (BlazePose's 256 x 256 segmentation mask: ~15 % of the
landmark model's time, and MediaPipe ignores it unless segmentation is asked for) is cut to the
nodes the kept outputs depend on before the session is built. The cut works on the protobuf wire
format of ``ModelProto`` directly (graph = field 7; in ``GraphProto`` nodes 1, initializers 5,
inputs 11, outputs 12, value_info 13; in ``NodeProto`` inputs 1, outputs 2), so no ``onnx``
package is needed; the kept nodes are copied byte for byte, so the kept outputs are computed
exactly as before (tested). A graph with control flow (If / Loop / Scan: sub-graphs reading
outer names) is left whole.
"""

from __future__ import annotations

__all__ = ["onnx_session", "prune_onnx"]

_CONTROL_FLOW = {b"If", b"Loop", b"Scan"}


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def _encode_varint(v: int) -> bytes:
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _fields(buf: bytes):
    """(field number, raw bytes of the whole field, payload for length-delimited fields or None)."""
    i, n = 0, len(buf)
    while i < n:
        start = i
        key, i = _varint(buf, i)
        num, wire = key >> 3, key & 7
        payload = None
        if wire == 0:
            _, i = _varint(buf, i)
        elif wire == 1:
            i += 8
        elif wire == 2:
            ln, i = _varint(buf, i)
            payload = buf[i:i + ln]
            i += ln
        elif wire == 5:
            i += 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield num, buf[start:i], payload


def _strings(payload: bytes, field: int) -> list[bytes]:
    return [p for num, _, p in _fields(payload) if num == field and p is not None]


def _field(num: int, payload: bytes) -> bytes:
    return _encode_varint((num << 3) | 2) + _encode_varint(len(payload)) + payload


def prune_onnx(model: bytes, outputs) -> bytes:
    """The serialized model cut to the nodes that `outputs` (graph output names) depend on.

    Args:
      model: a serialized ONNX ``ModelProto``.
      outputs: the graph outputs to keep; the others, and every node only they need, are dropped.

    Returns the model unchanged when it has control-flow nodes, when nothing would be dropped, or
    when it lacks one of `outputs` (the caller's own output check then reports it).
    """
    want = {o.encode() for o in outputs}
    head, graph, tail = [], None, []
    for num, raw, payload in _fields(model):
        if num == 7 and graph is None:
            graph = payload
        else:
            (head if graph is None else tail).append(raw)
    if graph is None:
        return model
    fields = list(_fields(graph))
    outs = [(raw, p) for num, raw, p in fields if num == 12]
    names = {_strings(p, 1)[0] for _, p in outs}
    if not want < names:  # nothing to drop, or an output it lacks (the caller's check names it)
        return model
    nodes = [(raw, p) for num, raw, p in fields if num == 1]
    needed, keep = set(want), set()
    for k in range(len(nodes) - 1, -1, -1):  # ONNX nodes are topologically sorted
        parts = {1: [], 2: [], 4: []}  # inputs, outputs, op_type
        for num, _, q in _fields(nodes[k][1]):
            if num in parts and q is not None:
                parts[num].append(q)
        if set(parts[4]) & _CONTROL_FLOW:
            return model
        if needed.intersection(parts[2]):
            keep.add(k)
            needed.update(parts[1])
    node_index = {id(raw): k for k, (raw, _) in enumerate(nodes)}
    kept = []
    for num, raw, p in fields:
        if num == 1:
            ok = node_index[id(raw)] in keep
        elif num == 12:
            ok = _strings(p, 1)[0] in want
        elif num == 5:  # TensorProto: name is field 8
            ok = (_strings(p, 8) or [b""])[0] in needed
        elif num in (11, 13):  # ValueInfoProto: name is field 1
            ok = (_strings(p, 1) or [b""])[0] in needed
        else:
            ok = True
        if ok:
            kept.append(raw)
    return b"".join(head) + _field(7, b"".join(kept)) + b"".join(tail)


def onnx_session(path, intra_op_threads: int = 1, *, outputs=None):
    """An onnxruntime CPU session; one intra-op thread is faster than two for these small models.

    Args:
      path: the ``.onnx`` file (a local path).
      intra_op_threads: threads inside one inference call.
      outputs: when given, the graph is cut to what these outputs need (`prune_onnx`).
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(intra_op_threads)
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    source = str(path)
    if outputs is not None:
        with open(source, "rb") as f:
            source = prune_onnx(f.read(), outputs)
    return ort.InferenceSession(source, sess_options=opts, providers=["CPUExecutionProvider"])
