"""FLOPs of a bundle's ONNX graphs, counted from the graphs themselves.

    python bench/flops.py BUNDLE_DIR [--window 24]

Counts 2 x multiply-adds of every Conv, ConvTranspose, Gemm and MatMul node after ONNX shape
inference with concrete input shapes (batch 1; the head over a `window`-frame sequence). Element-wise
ops, normalisation and softmax are left out: they are a small share here and not GEMM-shaped, so the
count is the work a GEMM peak can be compared with.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import onnx
from onnx import shape_inference


def _dims(vi) -> list[int] | None:
    d = [x.dim_value if x.HasField("dim_value") else None for x in vi.type.tensor_type.shape.dim]
    return None if any(v is None or v <= 0 for v in d) else d


def graph_flops(path: str | Path, inputs: dict[str, list[int]]) -> dict:
    """-> {"flops": total, "by_op": {op: flops}, "unresolved": [node names]}."""
    model = onnx.load(str(path))
    for inp in model.graph.input:
        if inp.name in inputs:
            for dim, value in zip(inp.type.tensor_type.shape.dim, inputs[inp.name]):
                dim.Clear()
                dim.dim_value = value
    model = shape_inference.infer_shapes(model, data_prop=True)
    g = model.graph
    shapes: dict[str, list[int] | None] = {}
    for vi in list(g.input) + list(g.value_info) + list(g.output):
        shapes[vi.name] = _dims(vi)
    for init in g.initializer:
        shapes[init.name] = list(init.dims)
    by_op: dict[str, int] = {}
    unresolved = []
    for n in g.node:
        if n.op_type not in ("Conv", "ConvTranspose", "Gemm", "MatMul"):
            continue
        ins = [shapes.get(x) for x in n.input]
        out = shapes.get(n.output[0])
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
        try:
            if n.op_type == "Conv":
                w = ins[1]  # (Cout, Cin/g, kh, kw)
                f = 2 * math.prod(out) * math.prod(w[1:])
            elif n.op_type == "ConvTranspose":
                x, w = ins[0], ins[1]  # x (N, Cin, H, W); w (Cin, Cout/g, kh, kw)
                f = 2 * math.prod(x) * math.prod(w[1:])
            elif n.op_type == "Gemm":
                a = ins[0]
                k = a[0] if attrs.get("transA", 0) else a[1]
                f = 2 * math.prod(out) * k
            else:  # MatMul
                a = ins[0]
                f = 2 * math.prod(out) * a[-1]
        except (TypeError, IndexError):
            unresolved.append(n.name or n.op_type)
            continue
        by_op[n.op_type] = by_op.get(n.op_type, 0) + int(f)
    return {"flops": sum(by_op.values()), "by_op": by_op, "unresolved": unresolved}


def bundle_flops(bundle: str | Path, window: int | None = None) -> dict:
    """Per-call FLOPs of the three graphs and what one streamed frame costs."""
    from strm.bundle.manifest import read_manifest

    bundle = Path(bundle)
    m = read_manifest(bundle)
    window = window or m.seq_len
    enc = graph_flops(bundle / "encoder.onnx", {"fpp": [1, 3, m.fpp.height, m.fpp.width]})
    head = graph_flops(bundle / "head.onnx", {"mu": [1, window, m.latent_dim]})
    dec = graph_flops(bundle / "decoder.onnx", {"latent": [1, m.latent_dim]})
    # The attention products (Q.K^T, A.V) have shapes that depend on runtime Reshapes; ONNX inference
    # leaves them open, so they are added from the config: 2 matmuls x 2 x L^2 x d_model per layer.
    cfg = m.config or {}
    attn = 0
    if head["unresolved"] and cfg.get("arch", m.arch) == "transformer":
        attn = cfg.get("n_layer", 8) * 2 * 2 * window * window * cfg.get("d_model", 256)
        head["flops"] += attn
        head["unresolved"] = []
    return {
        "window": window, "attention_from_config": attn,
        "encoder_per_frame": enc["flops"], "head_per_window": head["flops"], "decoder_per_gmp": dec["flops"],
        "streamed_frame": enc["flops"] + head["flops"],
        "streamed_frame_gmp": enc["flops"] + head["flops"] + dec["flops"],
        "naive_frame": window * enc["flops"] + head["flops"],
        "naive_frame_gmp": window * enc["flops"] + head["flops"] + dec["flops"],
        "unresolved": enc["unresolved"] + head["unresolved"] + dec["unresolved"],
        "by_op": {"encoder": enc["by_op"], "head": head["by_op"], "decoder": dec["by_op"]},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle")
    ap.add_argument("--window", type=int, default=None)
    args = ap.parse_args()
    r = bundle_flops(args.bundle, args.window)
    for k, v in r.items():
        print(f"{k}: {v / 1e6:,.1f} MFLOP" if isinstance(v, int) and k != "window" else f"{k}: {v}")


if __name__ == "__main__":
    main()
