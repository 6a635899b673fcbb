"""The Inception network (FID's pool3 features) on this machine's CPU in three runtimes, side by side:

- TorchScript, as evalkit runs it (:class:`evalkit.metrics.inception.Inception`: the loaded file,
  channels-last input);
- ONNX Runtime (``pip install onnxruntime``) on an ONNX export of the same network's ``layers``
  (``torch.onnx.export`` with ``dynamo=False``, the TorchScript exporter; the export also needs
  ``pip install onnx``);
- OpenVINO (``pip install openvino``) on that ONNX file, in float32 (``INFERENCE_PRECISION_HINT``
  f32: on a CPU with bfloat16 units OpenVINO would otherwise compute in bfloat16), at the batch's
  fixed shape;
- OpenVINO as evalkit runs it (``Inception(backend="openvino")``): converted from the TorchScript
  file by ``openvino.convert_model`` (no ONNX, no ``onnx`` package), any batch size.

Every runtime gets the same inputs (evalkit's top-down plans, resized in the default FID mode), the
same batch and the same number of threads; they take turns batch by batch (``--rounds`` times over
the images), so a change in the load of a shared machine falls on all alike (evalkit's OpenVINO
backend takes every core: the same as ``--threads`` where that is the machine's count). Printed:
images/s (wall clock and CPU time), the ratio to TorchScript, and the largest difference of the
features from TorchScript's. A runtime that is not
installed is skipped. The ONNX file and evalkit's OpenVINO conversion are made once per network
(by its sha1) in ``--cache``.

    nice -n 10 .venv/bin/python benchmarks/inception_backends.py [--images 64] [--batch 32] [--threads 2]
                                                                 [--rounds 2]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
import warnings
from pathlib import Path

import numpy as np


def export_onnx(layers, path: Path) -> float:
    """Export the TorchScript ``layers`` (normalised (B, 3, 299, 299) -> (B, 2048, 1, 1)) with a
    dynamic batch; returns the seconds it took."""
    import torch

    t0 = time.perf_counter()
    tmp = path.with_suffix(".part")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(layers, (torch.zeros(1, 3, 299, 299),), str(tmp), dynamo=False, opset_version=17,
                          input_names=["x"], output_names=["features"],
                          dynamic_axes={"x": {0: "batch"}, "features": {0: "batch"}})  # fmt: skip
    os.replace(tmp, path)
    return time.perf_counter() - t0


def main() -> None:
    import torch

    from evalkit.datasets import synthetic
    from evalkit.metrics import inception, topdown

    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=64, help="images through each runtime (rounded up to batches)")
    ap.add_argument("--batch", type=int, default=32, help="images a call, as evalkit's stage (32)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2, help="passes over the images")
    ap.add_argument("--cache", type=Path, default=inception.user_cache(), help="folder of the converted networks")
    args = ap.parse_args()

    path = inception.default_path()
    if path is None:
        print("inception: evalkit[metrics] is not installed; nothing to measure")
        return
    net = inception.Inception(path, dev=torch.device("cpu"))
    batches = max(1, -(-args.images // args.batch))
    layouts = synthetic.generate("bedroom", batches * args.batch, split="val", seed=0)
    rgb = topdown.colorize(topdown.draw_indices(layouts))
    t0 = time.perf_counter()
    inputs = [net.prepare(rgb[i : i + args.batch]) for i in range(0, len(rgb), args.batch)]
    prep = time.perf_counter() - t0
    print(f"{len(rgb)} top-down plans, batches of {args.batch}, {args.threads} threads, network {net.sha1[:12]}; "
          f"resize ({net.mode}) and scaling: {len(rgb) / prep:.0f} images/s, not counted below")  # fmt: skip

    torch.set_num_threads(args.threads)
    runners: dict[str, object] = {}

    def torchscript(x: torch.Tensor) -> np.ndarray:  # what Inception.features does after its resize
        with torch.no_grad():
            return net.model(x.contiguous(memory_format=torch.channels_last)).reshape(len(x), -1).numpy()

    runners["torchscript"] = torchscript

    want_ort = importlib.util.find_spec("onnxruntime") is not None
    want_ov = importlib.util.find_spec("openvino") is not None
    onnx_path = args.cache / f"inception-{net.sha1[:12]}.onnx"
    if (want_ort or want_ov) and not onnx_path.is_file():
        if importlib.util.find_spec("onnx") is None:
            print("onnx export: pip install onnx (torch.onnx.export needs it); the runtimes on ONNX skipped")
        else:
            args.cache.mkdir(parents=True, exist_ok=True)
            took = export_onnx(net.model.net.layers, onnx_path)
            print(f"onnx export (TorchScript exporter, dynamo=False) to {onnx_path}: {took:.0f} s")
    if not want_ort:
        print("onnxruntime: not installed; skipped")
    elif onnx_path.is_file():
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = args.threads, 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
        runners[f"onnxruntime {ort.__version__}"] = lambda x: sess.run(None, {"x": x.numpy()})[0].reshape(len(x), -1)
    if not want_ov:
        print("openvino: not installed; skipped")
    else:
        import openvino as ov

        if onnx_path.is_file():
            core = ov.Core()
            model = core.read_model(str(onnx_path))
            model.reshape({0: [args.batch, 3, 299, 299]})  # every batch here is full: a static shape
            compiled = core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": args.threads,
                                                         "INFERENCE_PRECISION_HINT": "f32",
                                                         "PERFORMANCE_HINT": "LATENCY"})  # fmt: skip
            request = compiled.create_infer_request()

            def openvino(x: torch.Tensor) -> np.ndarray:
                return request.infer({0: x.numpy()})[compiled.output(0)].reshape(len(x), -1).copy()

            runners[f"openvino {ov.__version__.split('-')[0]}"] = openvino
        t0 = time.perf_counter()
        with_ov = inception.Inception(path, dev=torch.device("cpu"), backend="openvino", cache=args.cache)
        print(f"evalkit's OpenVINO backend ready in {time.perf_counter() - t0:.1f} s ({with_ov.backend})")
        if with_ov.backend == "openvino":
            runners["openvino, evalkit"] = lambda x: with_ov._openvino(x.numpy())
            if args.threads != os.cpu_count():
                print(f"note: evalkit's OpenVINO backend runs on all {os.cpu_count()} cores, not {args.threads}")
    torch.set_num_threads(args.threads)

    torchscript(inputs[0])  # warm-up: TorchScript's executor optimises on its second call, the others compile
    for run in runners.values():
        run(inputs[0])
    wall = dict.fromkeys(runners, 0.0)
    cpu = dict.fromkeys(runners, 0.0)
    feats: dict[str, list[np.ndarray]] = {k: [] for k in runners}
    for i, x in enumerate(inputs * args.rounds):
        order = list(runners) if i % 2 == 0 else list(runners)[::-1]
        for name in order:
            t0, c0 = time.perf_counter(), time.process_time()
            feats[name].append(runners[name](x))
            wall[name] += time.perf_counter() - t0
            cpu[name] += time.process_time() - c0
    ref = np.concatenate(feats["torchscript"])
    n = len(rgb) * args.rounds
    base = n / wall["torchscript"]
    print(f"{'runtime':<22} {'images/s wall':>13} {'/s CPU':>8} {'vs TorchScript':>14} {'max |Δ features|':>17}")
    for name in runners:
        f = np.concatenate(feats[name])
        rate = n / wall[name]
        print(f"{name:<22} {rate:>13.2f} {n / cpu[name]:>8.2f} {rate / base:>13.2f}x "
              f"{np.abs(f - ref).max():>17.2e}")  # fmt: skip
    print(f"(features up to {np.abs(ref).max():.2f}; the bars: >= 1.5x TorchScript with features within 1e-4)")


if __name__ == "__main__":
    main()
