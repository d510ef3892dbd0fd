"""A plain Python grpcio server implementing the proto's StopCheck (and GetDetector) around the
bundles' modules: what a team would write first, and the reference the Rust server is measured
against. The Rust load generator drives it exactly as it drives the Rust server.

    python -m bench.serving.grpcio_server --models bench/out/models --listen 127.0.0.1:50061

It runs until SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from concurrent import futures
from pathlib import Path

import numpy as np


def serve_grpcio(models: Path, listen: str, threads: int, max_workers: int) -> None:
    """StopCheck and GetDetector for every bundle of `models`, the straightforward way: one
    thread per stream, the growing prefix scored with `score_last` at every step (with each
    step's `planned_actions` in its act row for a bundle that declares `plan_steps`)."""
    import grpc
    import torch

    from policystop.bundle import load_bundle
    from policystop.v1 import policystop_pb2 as pb
    from policystop.v1 import policystop_pb2_grpc as pb_grpc

    torch.set_num_threads(threads)
    bundles = {}
    for path in sorted(p for p in models.iterdir() if (p / "manifest.json").exists()):
        bundles[path.name] = load_bundle(path)

    def info(name: str) -> pb.DetectorInfo:
        _, m = bundles[name]
        cal = m.calibration
        return pb.DetectorInfo(
            name=name, kind=m.kind, obs_dim=m.obs_dim, act_dim=m.act_dim, max_horizon=m.max_horizon,
            aggregation=(pb.AGGREGATION_RUNNING_MAX if m.aggregation == "running_max"
                         else pb.AGGREGATION_INSTANTANEOUS),
            calibration=pb.Calibration(method=cal.method, alpha=cal.alpha, n_episodes=cal.n_episodes,
                                       source=cal.source, thresholds=cal.thresholds,
                                       n_conformal=cal.n_conformal or 0) if cal else None,
            module_sha256=m.module_sha256, torch_version=m.torch_version,
            schema_version=m.schema_version, plan_steps=m.plan_steps)

    class Servicer(pb_grpc.PolicyStopServicer):
        def GetDetector(self, request, context):
            if request.name not in bundles:
                context.abort(grpc.StatusCode.NOT_FOUND, f"unknown detector {request.name}")
            return info(request.name)

        def StopCheck(self, request_iterator, context):
            first = next(request_iterator)
            name = first.open.detector
            if name not in bundles:
                context.abort(grpc.StatusCode.NOT_FOUND, f"unknown detector {name}")
            module, m = bundles[name]
            thresholds = m.calibration.thresholds
            yield pb.StopCheckResponse(opened=pb.SessionOpened(
                episode_id=first.open.episode_id, detector=info(name),
                max_episode_steps=m.max_horizon, idle_timeout_ms=10000))
            obs = np.zeros((m.max_horizon, m.obs_dim), np.float32)
            # the module's act rows: the action, then the step's plan where the bundle reads one
            act = np.zeros((m.max_horizon, m.act_dim * (1 + m.plan_steps)), np.float32)
            n, aggregate, stopped = 0, None, None
            for request in request_iterator:
                started = time.perf_counter()
                step = request.step
                obs[n] = step.observation
                act[n, :m.act_dim] = step.action
                if m.plan_steps:  # unchecked like the rest: a step without a plan fails the stream
                    act[n, m.act_dim:] = step.planned_actions
                n += 1
                with torch.no_grad():
                    raw = float(module.score_last(torch.from_numpy(obs[None, :n]),
                                                  torch.from_numpy(act[None, :n]),
                                                  torch.tensor([n], dtype=torch.int64))[0])
                aggregate = raw if aggregate is None or m.aggregation == "instantaneous" \
                    else max(aggregate, raw)
                if stopped is None and aggregate > thresholds[step.index]:
                    stopped = step.index
                yield pb.StopCheckResponse(decision=pb.StepDecision(
                    index=step.index, score=aggregate, threshold=thresholds[step.index],
                    stop=stopped is not None,
                    reason=pb.STOP_REASON_THRESHOLD_CROSSED if stopped is not None else 0,
                    stop_index=stopped, accepted=True,
                    server_latency_us=max(1, int((time.perf_counter() - started) * 1e6))))

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers),
                         options=[("grpc.max_receive_message_length", 64 << 20)])
    pb_grpc.add_PolicyStopServicer_to_server(Servicer(), server)
    server.add_insecure_port(listen)
    server.start()
    print(f"grpcio server on {listen} with {', '.join(bundles)}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    stop.wait()
    server.stop(1).wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench.serving.grpcio_server", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", type=Path, required=True)
    parser.add_argument("--listen", default="127.0.0.1:50061")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--max-workers", type=int, default=300,
                        help="one thread per open stream (grpcio's sync server)")
    args = parser.parse_args(argv)
    serve_grpcio(args.models, args.listen, args.threads, args.max_workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
