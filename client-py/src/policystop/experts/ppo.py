"""PPO demonstrators (stable-baselines3) for our tasks: the reward, the training loop, the expert.

    CaregivingReward(env)                       the task's training reward (table below)
    train_expert(task, out, seed=0, ...)        -> TrainReport   PPO to a success target
    PPOExpert.load(model_dir, noise_std=0.0)    .act(obs) / .episode(env, seed) for `collect`

One place, read from top to bottom as cleanrl's single files are: reward, envs, evaluation,
training, expert. docs/ppo-experts.md holds the commands and what was measured.

Reward (per step, after action t; `info` is the env's, docs/dataset-format.md)
===============================================================================

    r = 10 * (progress_t - progress_{t-1})                   the task's progress gain
      + 10 * [success reached at this step]                  once: the episode ends there
      + w_reach * (d_{t-1} - d_t)                            approach: d = the tool's distance
                                                             (m) to the task's contact point
      - 1 * sum_s min(5, max(0, info[s] - limit_s) / limit_s)  over the safety limits below
      - 0.01 * |a_t|^2                                       effort (smooth motions)

The approach term is a difference of a potential, so it pays for moving closer and takes the
payment back for moving away: it guides the search, and a policy cannot farm it. Per task:

==================  ============================================================  =======
task                contact point (d is measured to it)                           w_reach
==================  ============================================================  =======
scratch_itch        the itch                                                      5
bed_bathing         the nearest target point not yet wiped                        5
arm_manipulation    beside the outer side of the forearm, at 77 % of the way      5
                    from shoulder to wrist (where the scripted demonstrator
                    pushes), at the forearm's height
feeding             the mouth (the spoon must bring the food there)               5
==================  ============================================================  =======

Safety limits (N, N, N, m/s): ``force_head`` 10, ``force_elsewhere`` 20, ``force_on_human`` 50,
``ee_speed`` 1.0, the limits a rollout is labelled `unsafe` by (`policy.labels.SAFETY_LIMITS`;
`experts` sits below `policy` in the package's layers, so they are repeated here and a test
checks that they agree). A step 10 % over a limit costs 0.1, one at twice the limit 1.

Training seeds: env i of the vector gets reset seed `seed + i` at the start and draws every later
episode's seed from its own generator; evaluation runs the held-out seeds EVAL_SEED_START... (no
demonstration, test, calibration or dynamics seed of the benchmark is among them).
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

from policystop.envs.registry import env_id_of, make_env
from policystop.progress import progress_bar

SAFETY_LIMITS = {"force_head": 10.0, "force_elsewhere": 20.0, "force_on_human": 50.0,
                 "ee_speed": 1.0}
PROGRESS_WEIGHT = 10.0
SUCCESS_BONUS = 10.0
SAFETY_WEIGHT = 1.0
SAFETY_TERM_CAP = 5.0
EFFORT_WEIGHT = 0.01
REACH_WEIGHT = {"scratch_itch": 5.0, "bed_bathing": 5.0, "arm_manipulation": 5.0,
                "feeding": 5.0}
ARM_CONTACT_FRACTION = 0.77
EVAL_SEED_START = 500_000
MODEL_FILE, NORM_FILE, STATE_FILE, CURVE_FILE = ("model.zip", "vecnormalize.pkl", "state.json",
                                                  "learning_curve.png")
BEST_DIR = "best"


# ----------------------------------------------------------------------------- reward
def contact_point(env) -> np.ndarray:
    """World point the task's tool has to reach (the table in the module docstring)."""
    env = env.unwrapped
    if env.task == "scratch_itch":
        return env.itch()[0]
    if env.task == "bed_bathing":
        tool = env.tool_pose()[0]
        points = [env.target_positions(link)[~wiped] for link, wiped in env.wiped.items()]
        points = np.concatenate(points) if points else np.zeros((0, 3))
        if len(points) == 0:
            return tool
        return points[np.argmin(np.linalg.norm(points - tool, axis=1))]
    if env.task == "arm_manipulation":
        shoulder, _, wrist = env.limb_axis_points()
        along = wrist - shoulder
        along[2] = 0.0
        along /= np.linalg.norm(along) + 1e-9
        outward = np.array([-along[1], along[0], 0.0])  # horizontal normal, away from the body
        if outward[1] < 0:  # the body lies towards -y of the arm (the robot's side is +y)
            outward = -outward
        point = shoulder + (wrist - shoulder) * ARM_CONTACT_FRACTION
        point[2] = wrist[2]
        return point + outward * (env.human.dims.forearm_radius + 0.01)
    if env.task == "feeding":
        return env.human.mouth(env.client)
    raise ValueError(f"no PPO reward for task {env.task!r}")


def tool_distance(env) -> float:
    return float(np.linalg.norm(env.unwrapped.tool_pose()[0] - contact_point(env)))


def reward_terms(task: str, info: dict, previous_progress: float, previous_distance: float,
                 distance: float, action: np.ndarray, success_now: bool) -> dict[str, float]:
    """The reward's terms for one step (their sum is the reward)."""
    safety = sum(min(SAFETY_TERM_CAP, max(0.0, float(info[name]) - limit) / limit)
                 for name, limit in SAFETY_LIMITS.items())
    return {"progress": PROGRESS_WEIGHT * (float(info["progress"]) - previous_progress),
            "success": SUCCESS_BONUS if success_now else 0.0,
            "reach": REACH_WEIGHT[task] * (previous_distance - distance),
            "safety": -SAFETY_WEIGHT * safety,
            "effort": -EFFORT_WEIGHT * float(np.sum(np.square(np.clip(action, -1, 1))))}


class CaregivingReward(gym.Wrapper):
    """Replaces the env's reward (its progress gain) by the training reward; `info["reward_terms"]`
    holds the terms. The env's observation, termination and info are unchanged."""

    def __init__(self, env):
        super().__init__(env)
        self.task = env.unwrapped.task
        if self.task not in REWARD_TASKS:
            raise ValueError(f"no PPO reward for task {self.task!r}; there is one for "
                             f"{', '.join(REWARD_TASKS)}")

    def reset(self, **kwargs):
        observation, info = self.env.reset(**kwargs)
        self._progress, self._success = float(info["progress"]), bool(info["success"])
        self._distance = tool_distance(self.env)
        return observation, info

    def step(self, action):
        observation, _, terminated, truncated, info = self.env.step(action)
        distance = tool_distance(self.env)
        terms = reward_terms(self.task, info, self._progress, self._distance, distance,
                             np.asarray(action), bool(info["success"]) and not self._success)
        self._progress, self._success, self._distance = (float(info["progress"]),
                                                         bool(info["success"]), distance)
        info = {**info, "reward_terms": terms}
        return observation, float(sum(terms.values())), terminated, truncated, info


REWARD_TASKS = tuple(REACH_WEIGHT)


# ----------------------------------------------------------------------------- evaluation
def evaluate(act, task: str, seeds, env=None) -> dict:
    """Runs `act(obs) -> action` on each seed: success rate, mean length, mean safety cost."""
    own = env is None
    env = make_env(task) if own else env
    successes, lengths = 0, []
    try:
        for seed in seeds:
            observation, info = env.reset(seed=int(seed))
            steps, done = 0, False
            while not done:
                observation, _, terminated, truncated, info = env.step(act(observation))
                steps, done = steps + 1, terminated or truncated
            successes += bool(info["success"])
            lengths.append(steps)
    finally:
        if own:
            env.close()
    return {"episodes": len(lengths), "success_rate": successes / max(1, len(lengths)),
            "mean_length": float(np.mean(lengths)) if lengths else 0.0}


# ----------------------------------------------------------------------------- training
@dataclass
class TrainConfig:
    task: str
    seed: int = 0
    timesteps: int = 2_000_000
    time_limit_min: float = 60.0
    target: float = 0.7            # stop once the held-out success rate reaches it
    n_envs: int = 8
    n_steps: int = 256             # per env per rollout: 2048 steps per update
    batch_size: int = 256
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    ent_coef: float = 0.0
    clip_range: float = 0.2
    net_arch: tuple[int, ...] = (128, 128)
    log_std_init: float = -0.5
    eval_every: int = 40_960       # env steps between evaluations (and checkpoints)
    eval_episodes: int = 20


@dataclass
class TrainReport:
    task: str
    timesteps: int
    seconds: float
    best_success_rate: float
    best_timesteps: int
    reached_target: bool
    curve: list = field(default_factory=list)
    out: str = ""


def _make_vec_env(config: TrainConfig, seed: int):
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    def one(i: int):
        return lambda: Monitor(CaregivingReward(make_env(config.task)))

    vec = DummyVecEnv([one(i) for i in range(config.n_envs)])
    vec.seed(seed)
    return vec


def model_sha(model_dir: str | Path) -> str:
    """The first 12 hex digits of the SHA-256 of the model's weights and normalisation. The
    weights are the zip's `policy.pth` member, not the zip: its other members carry the save's
    date and the machine's versions, which would name one model differently on every save."""
    model_dir = Path(model_dir)
    digest = hashlib.sha256()
    if (model_dir / MODEL_FILE).exists():
        with zipfile.ZipFile(model_dir / MODEL_FILE) as archive:
            digest.update(archive.read("policy.pth"))
    if (model_dir / NORM_FILE).exists():
        digest.update((model_dir / NORM_FILE).read_bytes())
    return digest.hexdigest()[:12]


def resolve_model_dir(model_dir: str | Path) -> Path:
    """The checkpoint a trained expert acts with: `best/` (the best held-out success) where there
    is one, else the last one."""
    model_dir = Path(model_dir)
    for candidate in (model_dir / BEST_DIR, model_dir):
        if (candidate / MODEL_FILE).exists() and (candidate / NORM_FILE).exists():
            return candidate
    raise ValueError(f"{model_dir}: no PPO model ({MODEL_FILE} and {NORM_FILE}); train one with "
                     "`policystop train-expert`")


def trained_task(model_dir: str | Path) -> str | None:
    """The task the model in `model_dir` was trained on (None where it has no state.json)."""
    state = Path(model_dir) / STATE_FILE
    return json.loads(state.read_text())["config"]["task"] if state.exists() else None


def expert_source(model_dir: str | Path, noise_std: float = 0.0) -> str:
    """How a store names demonstrations of this expert: "ppo:<sha>" (+ "+noise<std>")."""
    return f"ppo:{model_sha(resolve_model_dir(model_dir))}" + (
        f"+noise{noise_std:g}" if noise_std else "")


def plot_curve(curve: list[dict], task: str, target: float, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    steps = [c["timesteps"] for c in curve]
    ax.plot(steps, [100 * c["success_rate"] for c in curve], marker="o", label="success (held-out seeds)")
    ax.axhline(100 * target, color="grey", linestyle="--", label=f"target {target:.0%}")
    ax.set_xlabel("env steps")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(f"PPO on {task}")
    if curve:
        ax2 = ax.twinx()
        ax2.plot(steps, [c["mean_return"] for c in curve], color="tab:orange", alpha=0.6,
                 label="mean training return")
        ax2.set_ylabel("training return", color="tab:orange")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _save(model, vec, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / MODEL_FILE)
    vec.save(str(out / NORM_FILE))


def train_expert(config: TrainConfig, out: str | Path, resume: bool = False,
                 progress: bool = True) -> TrainReport:
    """PPO on the task's reward until the held-out success rate reaches `config.target`, the
    step budget is spent or the time limit passes; checkpoints at every evaluation."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(1)
    out = Path(out)
    state_path = out / STATE_FILE
    state = {"config": {**asdict(config), "net_arch": list(config.net_arch)},
             "env_id": env_id_of(config.task), "timesteps": 0, "seconds": 0.0, "curve": [],
             "best": {"success_rate": -1.0, "timesteps": 0}}
    if resume and (out / MODEL_FILE).exists():
        previous = json.loads(state_path.read_text())
        if previous["config"]["task"] != config.task:
            raise ValueError(f"{out} holds a {previous['config']['task']} model, not {config.task}")
        state.update({k: previous[k] for k in ("timesteps", "seconds", "curve", "best")})
        vec = VecNormalize.load(str(out / NORM_FILE), _make_vec_env(config, config.seed))
        model = PPO.load(out / MODEL_FILE, env=vec, device="cpu")
        # new episodes, not the first ones again: the envs' seeds move on by the steps done
        vec.seed(config.seed + state["timesteps"])
        print(f"train-expert {config.task}: resuming {out} at {model.num_timesteps} steps",
              file=sys.stderr, flush=True)
    else:
        if (out / MODEL_FILE).exists():
            raise ValueError(f"{out} already holds a model: pass --resume, or another --out")
        vec = VecNormalize(_make_vec_env(config, config.seed), norm_obs=True, norm_reward=True,
                           gamma=config.gamma)
        model = PPO("MlpPolicy", vec, n_steps=config.n_steps, batch_size=config.batch_size,
                    n_epochs=config.n_epochs, learning_rate=config.learning_rate,
                    gamma=config.gamma, gae_lambda=config.gae_lambda, ent_coef=config.ent_coef,
                    clip_range=config.clip_range, seed=config.seed, device="cpu", verbose=0,
                    policy_kwargs={"net_arch": list(config.net_arch),
                                   "log_std_init": config.log_std_init})
    eval_env = make_env(config.task)
    eval_seeds = range(EVAL_SEED_START, EVAL_SEED_START + config.eval_episodes)
    started, seconds_before = time.perf_counter(), state["seconds"]
    stop = {"target": False}

    def deterministic(observation):
        action, _ = model.predict(vec.normalize_obs(observation[None]), deterministic=True)
        return action[0]

    class Loop(BaseCallback):
        def __init__(self, bar):
            super().__init__()
            self.bar, self.returns, self.next_eval = bar, [], (
                (model.num_timesteps // config.eval_every) + 1) * config.eval_every

        def _on_step(self) -> bool:
            self.bar.update(model.num_timesteps - self.bar.n)
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    self.returns.append(info["episode"]["r"])
            elapsed = seconds_before + time.perf_counter() - started
            over_time = elapsed >= 60 * config.time_limit_min
            if model.num_timesteps >= self.next_eval or over_time:
                self.next_eval += config.eval_every
                result = evaluate(deterministic, config.task, eval_seeds, env=eval_env)
                point = {"timesteps": int(model.num_timesteps), "seconds": round(elapsed, 1),
                         "success_rate": result["success_rate"],
                         "mean_length": result["mean_length"],
                         "mean_return": float(np.mean(self.returns[-50:])) if self.returns else 0.0}
                state["curve"].append(point)
                state["timesteps"], state["seconds"] = point["timesteps"], point["seconds"]
                if result["success_rate"] > state["best"]["success_rate"]:
                    state["best"] = {"success_rate": result["success_rate"],
                                     "timesteps": point["timesteps"]}
                    _save(model, vec, out / BEST_DIR)
                _save(model, vec, out)
                state_path.write_text(json.dumps(state, indent=2) + "\n")
                plot_curve(state["curve"], config.task, config.target, out / CURVE_FILE)
                self.bar.set_postfix(success=f"{result['success_rate']:.2f}",
                                     best=f"{state['best']['success_rate']:.2f}", refresh=False)
                self.bar.write(f"train-expert {config.task}: {point['timesteps']} steps, "
                               f"{point['seconds'] / 60:.1f} min, held-out success "
                               f"{result['success_rate']:.0%} ({result['episodes']} seeds), mean "
                               f"length {result['mean_length']:.0f}, training return "
                               f"{point['mean_return']:.1f}", file=sys.stderr)
                if result["success_rate"] >= config.target:
                    stop["target"] = True
                    return False
            return not over_time

    remaining = max(0, config.timesteps - model.num_timesteps)
    out.mkdir(parents=True, exist_ok=True)
    with progress_bar(total=config.timesteps, initial=model.num_timesteps, disable=not progress,
                      desc=f"train-expert {config.task}", unit="step") as bar:
        if remaining:
            model.learn(remaining, callback=Loop(bar), reset_num_timesteps=False,
                        progress_bar=False)
    eval_env.close()
    vec.close()
    state["timesteps"] = int(model.num_timesteps)
    state["seconds"] = round(seconds_before + time.perf_counter() - started, 1)
    _save(model, vec, out)
    if not (out / BEST_DIR / MODEL_FILE).exists():
        _save(model, vec, out / BEST_DIR)
    state_path.write_text(json.dumps(state, indent=2) + "\n")
    if state["curve"]:
        plot_curve(state["curve"], config.task, config.target, out / CURVE_FILE)
    return TrainReport(task=config.task, timesteps=state["timesteps"], seconds=state["seconds"],
                       best_success_rate=max(0.0, state["best"]["success_rate"]),
                       best_timesteps=state["best"]["timesteps"], reached_target=stop["target"],
                       curve=state["curve"], out=str(out))


# ----------------------------------------------------------------------------- the expert
class PPOExpert:
    """A trained policy as a demonstrator: the mean action (deterministic), or that plus Gaussian
    noise of `noise_std` (in action units, clipped to [-1, 1]) from a generator seeded per
    episode by `collect`."""

    def __init__(self, model, obs_rms, clip_obs: float, epsilon: float, task: str, sha: str,
                 noise_std: float = 0.0):
        self.model, self.obs_rms, self.clip_obs, self.epsilon = model, obs_rms, clip_obs, epsilon
        self.task, self.sha, self.noise_std = task, sha, float(noise_std)
        self.rng = np.random.default_rng(0)

    @classmethod
    def load(cls, model_dir: str | Path, noise_std: float = 0.0) -> "PPOExpert":
        """The model in `model_dir`: its best checkpoint (`best/`) where there is one."""
        import pickle

        import torch
        from stable_baselines3 import PPO

        torch.set_num_threads(1)
        root, model_dir = Path(model_dir), resolve_model_dir(model_dir)
        state = json.loads((root / STATE_FILE).read_text()) if (root / STATE_FILE).exists() else {}
        with open(model_dir / NORM_FILE, "rb") as f:
            norm = pickle.load(f)
        model = PPO.load(model_dir / MODEL_FILE, device="cpu")
        task = state.get("config", {}).get("task", "")
        return cls(model, norm.obs_rms, norm.clip_obs, norm.epsilon, task, model_sha(model_dir),
                   noise_std)

    @property
    def source(self) -> str:
        return f"ppo:{self.sha}" + (f"+noise{self.noise_std:g}" if self.noise_std else "")

    def normalize(self, observation: np.ndarray) -> np.ndarray:
        return np.clip((observation - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon),
                       -self.clip_obs, self.clip_obs).astype(np.float32)

    def mean_action(self, observation: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(self.normalize(np.asarray(observation))[None],
                                       deterministic=True)
        return np.clip(action[0], -1.0, 1.0).astype(np.float32)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, observation: np.ndarray) -> np.ndarray:
        action = self.mean_action(observation)
        if self.noise_std > 0:
            action = np.clip(action + self.rng.normal(0.0, self.noise_std, action.shape), -1, 1)
        return action.astype(np.float32)

    def episode(self, env, seed: int):
        """One seeded demonstration (`experts.EpisodeResult`); the noise stream is derived from the
        episode seed as the scripted demonstrators' is."""
        from policystop.experts.runner import expert_seed, record_episode

        observation, _ = env.reset(seed=seed)
        self.reset(expert_seed(seed))
        return record_episode(env, seed, observation, self.act)


def describe(report: TrainReport) -> str:
    return (f"{report.task}: {report.timesteps} env steps in {report.seconds / 60:.1f} min, best "
            f"held-out success {report.best_success_rate:.0%} at {report.best_timesteps} steps, "
            f"target {'reached' if report.reached_target else 'not reached'}; model in "
            f"{report.out}")


__all__ = ["CaregivingReward", "PPOExpert", "TrainConfig", "TrainReport", "contact_point",
           "evaluate", "expert_source", "model_sha", "resolve_model_dir", "reward_terms",
           "train_expert", "trained_task"]
