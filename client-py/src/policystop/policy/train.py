"""Training loop of the diffusion policy: seeded, resumable, validated on held-out episodes.

The checkpoint (one file, `torch.save` of plain containers and tensors) holds the config, the
raw and the EMA policy (normalisers included, as module buffers), optimiser and LR-schedule
state, the sampling generator's state, the episode split and the loss history. Resuming from it
continues the exact run: same batches, same noise, bit-identical weights on the same machine.
"""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from policystop.progress import progress_bar

from .config import PolicyConfig
from .diffusion import CHECKPOINT_FORMAT, DiffusionPolicy, load_checkpoint
from .normalizer import MinMaxNormalizer
from .windows import EpisodeWindows

# Fixed-size, fixed-seed validation so that numbers are comparable across evaluations.
VALIDATION_WINDOWS = 1024
VALIDATION_SAMPLED_WINDOWS = 256


def split_episodes(n_episodes: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Train and validation episode ids; the split is by episode, never by step."""
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_val = min(max(1, round(val_fraction * n_episodes)), n_episodes - 1) if val_fraction > 0 and n_episodes > 1 else 0
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


def warmup_cosine(iteration: int, warmup_iters: int, total_iters: int) -> float:
    """LR multiplier: linear warm-up, then cosine decay to 0 at `total_iters`."""
    if iteration < warmup_iters:
        return (iteration + 1) / warmup_iters
    progress = (iteration - warmup_iters) / max(1, total_iters - warmup_iters)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


class ExponentialMovingAverage:
    """diffusion_policy's EMA: decay grows as 1 - (1 + step)^-power, capped at `max_decay`."""

    def __init__(self, policy: DiffusionPolicy, power: float, max_decay: float) -> None:
        self.policy = copy.deepcopy(policy).eval().requires_grad_(False)
        self.power, self.max_decay = power, max_decay
        self.updates = 0

    def decay(self) -> float:
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + self.updates) ** -self.power))

    @torch.no_grad()
    def update(self, policy: DiffusionPolicy) -> None:
        decay = self.decay()
        # Only the UNet is trained; the normalisers are fixed buffers and copied once at creation.
        for ema_param, param in zip(self.policy.model.parameters(), policy.model.parameters()):
            ema_param.lerp_(param, 1.0 - decay)
        self.updates += 1


@torch.no_grad()
def validate(policy: DiffusionPolicy, windows: EpisodeWindows, seed: int) -> dict[str, float]:
    """Denoising loss and sampled-action error (normalised units) on fixed validation windows."""
    device = policy.obs_normalizer.scale.device
    generator = torch.Generator().manual_seed(seed)
    ids = torch.randperm(len(windows), generator=generator)[:VALIDATION_WINDOWS]
    obs, actions = (x.to(device) for x in windows.batch(ids))
    loss = policy.compute_loss(obs, actions, generator).item()
    obs, actions = (x.to(device) for x in windows.batch(ids[:VALIDATION_SAMPLED_WINDOWS]))
    predicted = policy.sample_action_sequence(obs, generator)
    normalize = policy.action_normalizer.normalize
    action_mse = torch.mean((normalize(predicted) - normalize(actions)) ** 2).item()
    return {"val_loss": loss, "val_action_mse": action_mse}


def _save_atomically(checkpoint: dict, path: Path) -> None:
    partial = path.with_name(path.name + ".partial")
    torch.save(checkpoint, partial)
    partial.replace(path)


def train(
    episodes: list[dict[str, np.ndarray]],
    config: PolicyConfig,
    out_path: str | Path,
    *,
    resume: bool = False,
    device: str = "cpu",
    source: dict | None = None,
    progress: bool = True,
    stop_after: int | None = None,
) -> dict:
    """Train on `episodes` (each with `state [T, obs_dim]` and `action [T, action_dim]`).

    Writes the checkpoint to `out_path` every `checkpoint_every` iterations and at the end, and
    appends one JSON line per evaluation to `<out_path stem>.log.jsonl`. With `resume`, an
    existing checkpoint at `out_path` (same config) is continued. `stop_after` ends this call
    (with a checkpoint) after that many iterations, so a long run can be done in slices.
    Returns the checkpoint as last written.
    """
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    log_path = out_path.with_suffix(".log.jsonl")
    config = config.replace(obs_dim=int(episodes[0]["state"].shape[-1]), action_dim=int(episodes[0]["action"].shape[-1]))
    train_ids, val_ids = split_episodes(len(episodes), config.val_fraction, config.seed)

    def windows_of(ids: list[int]) -> EpisodeWindows:
        return EpisodeWindows.from_episodes(
            [episodes[i] for i in ids], config.horizon, config.n_obs_steps, config.n_action_steps
        )

    train_windows = windows_of(train_ids)
    val_windows = windows_of(val_ids) if val_ids else None

    torch.manual_seed(config.seed)  # UNet initialisation
    policy = DiffusionPolicy(
        config,
        MinMaxNormalizer.fit(train_windows.state.numpy()),
        MinMaxNormalizer.fit(train_windows.action.numpy()),
    ).to(device)
    ema = ExponentialMovingAverage(policy, config.ema_power, config.ema_max_decay)
    optimizer = torch.optim.AdamW(
        policy.model.parameters(), lr=config.learning_rate, betas=config.adam_betas, weight_decay=config.weight_decay
    )
    lr_schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda i: warmup_cosine(i, config.warmup_iters, config.num_iters)
    )
    generator = torch.Generator().manual_seed(config.seed + 1)
    history: list[dict] = []
    start_iteration = 0

    if resume and out_path.exists():
        checkpoint = load_checkpoint(out_path, device)
        if checkpoint["config"] != config.to_dict():
            changed = sorted(k for k, v in config.to_dict().items() if checkpoint["config"].get(k) != v)
            raise ValueError(f"cannot resume {out_path}: config differs in {changed}")
        if checkpoint["split"] != {"train_episodes": train_ids, "val_episodes": val_ids}:
            raise ValueError(f"cannot resume {out_path}: it was trained on a different set of episodes")
        policy.load_state_dict(checkpoint["policy"])
        ema.policy.load_state_dict(checkpoint["ema_policy"])
        ema.updates = checkpoint["ema_updates"]
        optimizer.load_state_dict(checkpoint["optimizer"])
        lr_schedule.load_state_dict(checkpoint["lr_schedule"])
        generator.set_state(checkpoint["generator_state"])
        history = checkpoint["history"]
        start_iteration = checkpoint["iteration"]
    elif log_path.exists():
        log_path.unlink()  # a fresh run starts a fresh log

    def checkpoint_at(iteration: int) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "config": config.to_dict(),
            "iteration": iteration,
            "policy": policy.state_dict(),
            "ema_policy": ema.policy.state_dict(),
            "ema_updates": ema.updates,
            "optimizer": optimizer.state_dict(),
            "lr_schedule": lr_schedule.state_dict(),
            "generator_state": generator.get_state(),
            "split": {"train_episodes": train_ids, "val_episodes": val_ids},
            "source": dict(source or {}),
            "history": history,
        }

    policy.train()
    running_loss, running_count = 0.0, 0
    started = time.perf_counter()
    end_iteration = config.num_iters if stop_after is None else min(config.num_iters, start_iteration + stop_after)
    bar = progress_bar(range(start_iteration, end_iteration), initial=start_iteration, total=config.num_iters,
               desc="train-policy", disable=not progress, dynamic_ncols=True, mininterval=1.0)
    for iteration in bar:
        obs, actions = train_windows.sample(config.batch_size, generator)
        loss = policy.compute_loss(obs.to(device), actions.to(device), generator)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        lr_schedule.step()
        ema.update(policy)
        running_loss += loss.item()
        running_count += 1
        done = iteration + 1
        if done % 50 == 0:
            bar.set_postfix(loss=f"{running_loss / running_count:.4f}", refresh=False)
        if done % config.eval_every == 0 or done == config.num_iters:
            record = {
                "iteration": done,
                "train_loss": running_loss / running_count,
                "lr": lr_schedule.get_last_lr()[0],
                "elapsed_s": time.perf_counter() - started,
            }
            if val_windows is not None:
                record |= validate(ema.policy, val_windows, config.seed)
            history.append(record)
            with log_path.open("a") as log:
                log.write(json.dumps(record) + "\n")
            if progress:
                bar.write(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in record.items()))
            running_loss, running_count = 0.0, 0
        if done % config.checkpoint_every == 0 or done == end_iteration:
            _save_atomically(checkpoint_at(done), out_path)
    bar.close()
    return checkpoint_at(max(start_iteration, end_iteration))
