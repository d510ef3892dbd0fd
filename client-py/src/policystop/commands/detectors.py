"""The detectors' subcommands: `train-detectors`, `combine` and `calibrate`.

    policystop train-detectors --data demos.zarr --kinds all --out models/feeding/ --seed 0 \
        --dynamics rollouts.zarr
    policystop train-detectors --data demos.zarr --kinds progress_lag --dynamics rollouts.zarr \
        --config '{"score": "rate", "start_at": 0.05, "rate_smoothing": 20.0}' --out models/bb/
    policystop combine --detector models/feeding/force_forecast --partner models/feeding/envelope \
        --out models/feeding/force_forecast_or_envelope
    policystop calibrate --bundles models/feeding/ --episodes held-out.zarr --source demonstrations
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from policystop.bundle import CALIBRATION_SOURCES, MANIFEST_FILE, Calibration, read_manifest
from policystop.calibrate import ALPHA_SPLIT, calibrate_bundle, false_stop_probability
from policystop.data import EpisodeStore
from policystop.detectors import (DETECTORS, KINDS, Detector, Trajectory, make_detector,
                                  split_train_val)
from policystop.detectors.combination import combine_bundles
from policystop.policy.labels import is_normal


def register(subparsers: argparse._SubParsersAction) -> None:
    train = subparsers.add_parser(
        "train-detectors", help="train stopping detectors on demonstrations and export bundles")
    train.add_argument("--data", required=True,
                       help="demonstrations (replay-buffer zarr; a plain diffusion-policy replay "
                            "buffer without meta/seed and meta/success is read as successful "
                            "demonstrations)")
    train.add_argument("--kinds", default="all", help=f"'all' or a comma list of {','.join(KINDS)}")
    train.add_argument("--out", required=True, help="models directory; one bundle per kind")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--epochs-scale", type=float, default=1.0,
                       help="multiplies every method's epoch count (the training-time budget)")
    train.add_argument("--val-fraction", type=float, default=0.1,
                       help="demonstrations held out for model selection")
    train.add_argument("--dynamics",
                       help="unlabelled policy rollouts (zarr, on seeds of their own) for the kinds "
                            "that learn the task's dynamics from them (plan_forecast, "
                            "force_forecast; progress_lag needs them); their labels are never "
                            "read")
    train.add_argument("--config", type=parse_config, default={}, metavar="JSON",
                       help="fields of the kinds' configuration to override, as a JSON object "
                            "(the presets' detector_overrides), e.g. "
                            "'{\"score\": \"rate\"}' for progress_lag; every kind in --kinds "
                            "must have them")
    train.set_defaults(func=train_detectors_command)

    combine = subparsers.add_parser(
        "combine", help="one bundle that stops when a detector OR its partner would "
                        "(uncalibrated; `calibrate` splits alpha between the two)")
    combine.add_argument("--detector", required=True, help="the detector's bundle (it must stream)")
    combine.add_argument("--partner", required=True,
                         help="the partner's bundle (the envelope, or another kind that streams)")
    combine.add_argument("--out", required=True, help="the combination's bundle directory")
    combine.set_defaults(func=combine_command)

    calibrate = subparsers.add_parser(
        "calibrate", help="per-step stop thresholds by functional conformal prediction "
                          "(a combination: each component at alpha/2)")
    calibrate.add_argument("--bundles", required=True, help="models directory (or one bundle)")
    calibrate.add_argument("--episodes", required=True,
                           help="held-out successful episodes (zarr), disjoint from the test set")
    calibrate.add_argument("--source", required=True, choices=CALIBRATION_SOURCES)
    calibrate.add_argument("--alpha", type=float, default=0.05, help="false-stop rate bound")
    calibrate.add_argument("--band-fraction", type=float, default=0.5,
                           help="share of the episodes that fits the band mu_t, sigma_t")
    calibrate.add_argument("--seed", type=int, default=0, help="seed of the band/conformal split")
    calibrate.set_defaults(func=calibrate_command)


def read_normal_episodes(path: str | Path, source: str = "demonstrations"
                         ) -> tuple[list[Trajectory], str]:
    """The store's safe successes (`policy.labels.is_normal`): detectors learn normal behaviour
    from them, and only they calibrate a false-stop bound. Also returns the store's kind
    ("labelled" or "replay_buffer"): a plain replay buffer's episodes are all taken as successful
    demonstrations (said on stderr), so it cannot stand for `source` "rollouts"."""
    store = EpisodeStore(path)
    if store.is_plain_replay_buffer:
        if source != "demonstrations":
            raise SystemExit(f"{store.describe()}; {source} need their own success labels "
                             "(meta/seed and meta/success)")
        print(store.describe(), file=sys.stderr, flush=True)
    kind = "replay_buffer" if store.is_plain_replay_buffer else "labelled"
    return [Trajectory.of(e) for e in store if is_normal(e.meta)], kind


def data_sha256(episodes: list[Trajectory]) -> str:
    """Fingerprint of the training data, recorded in every bundle it trains."""
    digest = hashlib.sha256()
    for e in episodes:
        digest.update(np.ascontiguousarray(e.obs, dtype=np.float32).tobytes())
        digest.update(np.ascontiguousarray(e.act, dtype=np.float32).tobytes())
    return digest.hexdigest()


def parse_kinds(text: str) -> list[str]:
    kinds = list(KINDS) if text == "all" else [k.strip() for k in text.split(",") if k.strip()]
    unknown = sorted(set(kinds) - set(KINDS))
    if unknown:
        raise SystemExit(f"unknown detector kinds {unknown}; known: {', '.join(KINDS)}")
    return kinds


def parse_config(text: str) -> dict:
    try:
        config = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"not JSON: {e}") from None
    if not isinstance(config, dict):
        raise argparse.ArgumentTypeError("must be a JSON object of configuration fields")
    return config


def make_configured(kind: str, epochs_scale: float, config: dict) -> Detector:
    """`make_detector` with `config`'s fields, refused by name when `kind` has none of one."""
    fields = DETECTORS[kind].config_class.__dataclass_fields__
    unknown = sorted(set(config) - set(fields))
    if unknown:
        raise SystemExit(f"{kind} has no configuration field {', '.join(unknown)}; "
                         f"its fields: {', '.join(fields)}")
    try:
        return make_detector(kind, **{"epochs_scale": epochs_scale, **config})
    except (TypeError, ValueError) as e:
        raise SystemExit(f"{kind}: invalid --config: {e}") from None


def train_detectors_command(args: argparse.Namespace) -> int:
    kinds = parse_kinds(args.kinds)
    # made (and a bad --config refused) before any data is read or anything trained
    detectors = {kind: make_configured(kind, args.epochs_scale, args.config) for kind in kinds}
    needing = [k for k in kinds if DETECTORS[k].requires_dynamics]
    if needing and not args.dynamics:
        raise SystemExit(f"{', '.join(needing)} learn from unlabelled policy rollouts: give "
                         "--dynamics, or leave them out of --kinds")
    demos, data_kind = read_normal_episodes(args.data)
    train, val = split_train_val(demos, args.val_fraction, args.seed)
    provenance = dict(data=str(args.data), data_sha256=data_sha256(demos),
                      val_fraction=args.val_fraction, data_kind=data_kind)
    # every rollout, whatever its outcome: they teach what a motion does, not what is normal
    dynamics = [Trajectory.of(e) for e in EpisodeStore(args.dynamics)] if args.dynamics else []
    learnt_from = (dict(dynamics=str(args.dynamics), dynamics_sha256=data_sha256(dynamics))
                   if dynamics else {})
    for kind, detector in detectors.items():
        learns = detector.learns_dynamics
        info = detector.fit(train, val, seed=args.seed, dynamics=dynamics if learns else ())
        path = detector.export(Path(args.out) / kind,
                               training={**provenance, **(learnt_from if learns else {})})
        print(json.dumps(dict(kind=kind, bundle=str(path), train_seconds=info["train_seconds"],
                              best_epoch=info["best_epoch"], best_val_loss=info["best_val_loss"])),
              flush=True)
    return 0


def calibrate_command(args: argparse.Namespace) -> int:
    root = Path(args.bundles)
    bundles = [root] if (root / MANIFEST_FILE).exists() else sorted(
        p.parent for p in root.glob(f"*/{MANIFEST_FILE}"))
    if not bundles:
        raise SystemExit(f"no bundles under {root}")
    episodes, _ = read_normal_episodes(args.episodes, args.source)
    for bundle in bundles:
        calibration = calibrate_bundle(bundle, episodes, args.alpha, args.source,
                                       args.band_fraction, args.seed)
        printed = dict(bundle=str(bundle), method=calibration.method, alpha=calibration.alpha,
                       source=calibration.source, n_episodes=calibration.n_episodes,
                       n_conformal=calibration.n_conformal)
        if calibration.method == ALPHA_SPLIT:
            components = read_manifest(bundle).training["components"]
            printed["components"] = [chance_summary(c["name"], Calibration(**{
                k: v for k, v in c["calibration"].items() if k != "seed"})) for c in components]
            # the union bound: the chances of the two components' stops add up at most
            printed["false_stop_chance_mean_bound"] = sum(
                c["false_stop_chance_mean"] for c in printed["components"])
        else:
            printed.update(chance_summary(None, calibration))
        print(json.dumps(printed), flush=True)
    return 0


def chance_summary(name: str | None, calibration: Calibration) -> dict:
    chance = false_stop_probability(calibration.n_conformal, calibration.alpha)
    return {**({"name": name, "alpha": calibration.alpha, "n_conformal": calibration.n_conformal}
               if name else {}),
            "false_stop_chance_mean": float(chance.mean()),
            "false_stop_chance_q975": float(chance.ppf(0.975)),
            "threshold_first": calibration.thresholds[0],
            "threshold_last": calibration.thresholds[-1]}


def combine_command(args: argparse.Namespace) -> int:
    path = combine_bundles(args.detector, args.partner, args.out)
    manifest = read_manifest(path)
    print(json.dumps(dict(bundle=str(path), kind=manifest.kind,
                          components=manifest.training["components"])), flush=True)
    return 0
