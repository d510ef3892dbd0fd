"""The benchmark's sizes (presets) and what one run does (`BenchmarkConfig`)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from policystop.envs.registry import ASSISTIVE_PREFIX, TASKS

TEST_SEED_START = 100_000  # the study's test seeds 100000-100199
CALIBRATION_SEED_START = 200_000  # disjoint from the test and demonstration seeds
# Unlabelled rollouts a forecasting kind learns the task's dynamics from (`learns_dynamics`):
# disjoint from the others, so that neither the thresholds nor the test set are fitted on
DYNAMICS_SEED_START = 300_000

# "policy": demonstrations, policy, test and calibration rollouts, the policy report;
# "prepare": that and the calibrated bundles; "evaluate": what needs the server; "all": both.
STAGE_GROUPS = ("all", "policy", "prepare", "evaluate")

# the preset's counts that a task can set for itself (`Preset.task_counts`) and the command line
# can override for every task (BenchmarkConfig's fields of these names)
OVERRIDABLE_COUNTS = ("guard_episodes", "calibration_episodes", "dynamics_episodes")


@dataclass(frozen=True)
class Combination:
    """A served bundle that stops when `detector` OR `partner` (two of the preset's kinds) would,
    made from their bundles and calibrated with alpha split between them
    (`detectors.combination`, docs/bundle-format.md). `tasks`: where it is made (None: every
    task), for a partner chosen on one task's validation rollouts."""

    name: str
    detector: str
    partner: str
    tasks: tuple[str, ...] | None = None

    @property
    def components(self) -> tuple[str, str]:
        return self.detector, self.partner

    def applies_to(self, task: str) -> bool:
        return self.tasks is None or task in self.tasks


# The deployable pair: the force forecast stops before impacts, the envelope whatever else leaves
# the demonstrations' band (a stall, a spill, a drift that touches nobody)
FORCE_FORECAST_OR_ENVELOPE = Combination("force_forecast_or_envelope", "force_forecast", "envelope")
# On Arm Manipulation the force forecast stops harm, not the failures that hurt nobody; the CNN
# ensemble stops those. Chosen among the envelope, MLP and CNN partners on the validation
# rollouts (embedded default, alpha 0.1: 29 of 53 unsafe stopped before harm and 100 of 113
# failures by step 100, against the envelope's 27 and 41; scripts/detector_variants.py --pairs,
# docs/results/stop-before-harm.md). Our task only, as the safety margin.
FORCE_FORECAST_OR_CNN_ARM = Combination("force_forecast_or_cnn_ensemble", "force_forecast",
                                        "cnn_ensemble", tasks=("arm_manipulation",))


@dataclass(frozen=True)
class Preset:
    demos: dict[str, int]
    policy_iters: dict[str, int]
    test_episodes: int
    calibration_episodes: int
    detector_epochs_scale: float
    guard_episodes: int
    alpha: float
    # "demonstrations": thresholds from held-out demonstrations (fully offline);
    # "rollouts": from the successful calibration rollouts of the policy.
    calibration_source: str
    # Share of the demonstrations held out for calibration in the offline mode.
    calibration_holdout: float = 0.2
    # Unlabelled policy rollouts for the kinds that learn dynamics from them (0: none recorded,
    # those kinds learn from the demonstrations alone).
    dynamics_episodes: int = 0
    # PolicyConfig fields that differ from the defaults, per task.
    policy_overrides: dict[str, dict] = field(default_factory=dict)
    # Detector config fields that differ from a kind's defaults, per task and kind
    # ({task: {kind: {field: value}}}), each chosen on validation data
    # (docs/results/stop-before-harm.md)
    detector_overrides: dict[str, dict[str, dict]] = field(default_factory=dict)
    kinds: tuple[str, ...] = ("mlp_ensemble", "cnn_ensemble", "mvt_flow", "wm_mvt_flow", "vae",
                              "tranad", "envelope", "phase_novelty", "plan_forecast",
                              "force_forecast", "progress_lag")
    # made and calibrated after their components; evaluated and guarded like the kinds
    combinations: tuple[Combination, ...] = (FORCE_FORECAST_OR_ENVELOPE, FORCE_FORECAST_OR_CNN_ARM)
    # kinds made on some tasks only ({kind: tasks}); a kind not named here is made on every task
    kind_tasks: dict[str, tuple[str, ...]] = field(default_factory=dict)
    # counts that differ from the preset's on a task ({task: {count: n}}, counts of
    # OVERRIDABLE_COUNTS); `for_task` applies them
    task_counts: dict[str, dict[str, int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for c in self.combinations:
            missing = [k for k in c.components if k not in self.kinds]
            if missing or c.name in self.kinds:
                raise ValueError(f"combination {c.name}: components {missing} are not among the "
                                 f"preset's kinds, or its name is one of them")
        unknown = [k for k in self.kind_tasks if k not in self.kinds]
        partial = [c.name for c in self.combinations for k in c.components if k in self.kind_tasks]
        if unknown or partial:
            raise ValueError(f"kind_tasks names {unknown}, none of the preset's kinds, or a "
                             f"combination's component ({partial})")
        for task, kinds in self.detector_overrides.items():
            unknown = [k for k in kinds if k not in self.kinds]
            if unknown:
                raise ValueError(f"detector overrides on {task} for {unknown}, none of the "
                                 f"preset's kinds")
        for task, counts in self.task_counts.items():
            unknown = [c for c in counts if c not in OVERRIDABLE_COUNTS]
            if unknown:
                raise ValueError(f"task counts on {task} for {unknown}, none of "
                                 f"{', '.join(OVERRIDABLE_COUNTS)}")

    def for_task(self, task: str) -> Preset:
        """The preset with `task`'s own counts in place of its defaults."""
        return replace(self, **self.task_counts.get(task, {}))

    def detector_config(self, task: str, kind: str) -> dict:
        """The fields of `kind`'s config that differ from its defaults on `task`."""
        return self.detector_overrides.get(task, {}).get(kind, {})

    def combinations_for(self, task: str) -> tuple[Combination, ...]:
        return tuple(c for c in self.combinations if c.applies_to(task))

    def kinds_for(self, task: str) -> tuple[str, ...]:
        """The kinds made on `task`."""
        return tuple(k for k in self.kinds if task in self.kind_tasks.get(k, (task,)))

    def detectors(self, task: str) -> tuple[str, ...]:
        """Every served detector's name on `task`: its kinds, then its combinations."""
        return self.kinds_for(task) + tuple(c.name for c in self.combinations_for(task))


def per_task(values: dict) -> dict:
    """A per-task setting for our tasks and the fork's same-named ones ("assistive:feeding")."""
    return {**values, **{ASSISTIVE_PREFIX + task: value for task, value in values.items()}}


# Arm Manipulation's harm is the robot's total force on the person, mostly its links', which the
# observation lacks: the force forecast learns the safety margin from the dynamics rollouts'
# recorded signals instead of the tool's force (validation, embedded default: 33 of 53 unsafe
# calibration rollouts stopped before harm against 15; docs/results/stop-before-harm.md), and
# reads the monitor's own sensors, the contact force and the links' clearance (validation,
# alpha 0.05, 600 calibration and 1000 dynamics rollouts: 94 of 171 unsafe stopped before harm
# against 85, 155 of 340 failures by step 100 against 136; "The monitor's own sensors"). Our task
# only: the fork's was not validated with it, and its env has no such sensors.
ARM_SAFETY_MARGIN = {"arm_manipulation": {"force_forecast": {"target": "safety_margin",
                                                             "sensors": True}}}
# Bed Bathing's progress lag is scored as the rate since the task began: how long the approach
# takes varies between successes, and as the share left to do their slowest set every threshold
# (validation, embedded default, seed 2's 1000 calibration rollouts: 302 of 652 failures stopped
# before step 100 against 214, 29 of 345 safe successes against 33;
# docs/results/stop-before-harm.md, "The rate since the task began"). Our task only.
BED_BATHING_PROGRESS_RATE = {"bed_bathing": {"progress_lag": {
    "score": "rate", "start_at": 0.05, "rate_smoothing": 20.0}}}


def merge_overrides(*overrides: dict[str, dict[str, dict]]) -> dict[str, dict[str, dict]]:
    """Detector overrides ({task: {kind: {field: value}}}) merged per task and kind, the later
    ones' fields winning."""
    merged: dict[str, dict[str, dict]] = {}
    for override in overrides:
        for task, kinds in override.items():
            for kind, fields in kinds.items():
                merged.setdefault(task, {}).setdefault(kind, {}).update(fields)
    return merged


DETECTOR_OVERRIDES = merge_overrides(ARM_SAFETY_MARGIN, BED_BATHING_PROGRESS_RATE)
# At the embedded default's epochs scale (0.1: 200 epochs) the increments were still improving at
# the end (best epoch 188-191 of 200, seeds 0 and 1); twice the epochs (validation, seed 1's 1000
# calibration rollouts: 444 of 764 failures stopped before step 100 against 350, 21 of 234 safe
# successes against 22; docs/results/stop-before-harm.md, "A longer fit"). The paper preset's
# scale 1.0 already gives 2000.
SMALL_DETECTOR_OVERRIDES = merge_overrides(DETECTOR_OVERRIDES,
                                           {"bed_bathing": {"progress_lag": {"epochs": 4000}}})

PRESETS = {
    # Every stage and every report file at the least size that runs them; the numbers mean
    # nothing (the end-to-end test runs it).
    # 9 of the 20 demonstrations calibrate: the combination's alpha/2 = 0.125 needs 7 conformal
    # episodes and 2 for the band.
    "smoke": Preset(demos=per_task({t: 20 for t in TASKS}),
                    policy_iters=per_task({t: 4 for t in TASKS}),
                    test_episodes=12,
                    calibration_episodes=0, detector_epochs_scale=0.02, guard_episodes=3,
                    alpha=0.25, calibration_source="demonstrations", calibration_holdout=0.45,
                    dynamics_episodes=4),
    # The embedded default: reduced counts and epochs, sized for one task on a 2-core machine.
    # A third of the paper's iterations at three times its learning rate: on Feeding the policy
    # then succeeds about half the time (150 demonstrations at the paper's rate: 10 of 60 seeds).
    # Thresholds come from the policy's own safe successes (200 calibration rollouts), as at
    # paper size: calibrated on demonstrations, which the policy's successes are not
    # exchangeable with, the guard stopped nearly every episode.
    # Bed bathing takes the paper's 1000 demonstrations and a third of its 12000 iterations: at
    # 250 and 2000 its policy succeeded on 9 of 200 calibration rollouts, too few to calibrate;
    # at 1000 and 4000 on 68 (seed 0, docs/results/stop-before-harm.md).
    "small": Preset(demos=per_task({"feeding": 250, "bed_bathing": 1000, "scratch_itch": 250,
                                    "arm_manipulation": 250}),
                    # The fork's Scratch Itch takes the paper preset's 6000: on the calibration
                    # seeds 200000-200029 its policy succeeded on 4 of 30 at 6000, on
                    # none at 2000 (docs/assistive-gym.md)
                    policy_iters={**per_task({"feeding": 2000, "bed_bathing": 4000,
                                              "scratch_itch": 2000, "arm_manipulation": 2000}),
                                  "assistive:scratch_itch": 6000},
                    # Scratch itch executes 2 planned actions per call, as at paper size: with 8
                    # its policy succeeded on 14 of 200 calibration rollouts, too few to
                    # calibrate; with 2 on 62 (seed 0, docs/results/stop-before-harm.md)
                    policy_overrides=per_task({
                        "feeding": {"learning_rate": 3e-4},
                        "bed_bathing": {"learning_rate": 3e-4},
                        "scratch_itch": {"learning_rate": 3e-4, "n_action_steps": 2},
                        "arm_manipulation": {"learning_rate": 3e-4}}),
                    test_episodes=60, calibration_episodes=200, detector_epochs_scale=0.1,
                    guard_episodes=30, alpha=0.1, calibration_source="rollouts",
                    dynamics_episodes=200, detector_overrides=SMALL_DETECTOR_OVERRIDES,
                    # without plan_forecast, which the force forecast superseded on the validation
                    # rollouts (79 of 149 impacts stopped before the harm against 16,
                    # docs/results/stop-before-harm.md), to keep the main job within 20 minutes
                    kinds=("mlp_ensemble", "cnn_ensemble", "mvt_flow", "wm_mvt_flow", "vae",
                           "tranad", "envelope", "phase_novelty", "force_forecast",
                           "progress_lag"),
                    # where a failure is progress too slow (validation, Bed Bathing: 69 of 132
                    # calibration failures stopped before step 100, 7 of 65 safe successes;
                    # docs/results/stop-before-harm.md); not on Feeding, within its 20 minutes
                    kind_tasks={"progress_lag": ("bed_bathing", "scratch_itch")},
                    # Bed Bathing's policy succeeds safely a quarter to a third of the time, so
                    # 200 calibration rollouts give about 65 safe successes, 33 of them
                    # conformal, each 3 % of the false-stop budget; the progress lag's band then
                    # stopped 4 of 7 guarded safe successes on seed 0, one over the limit. 1000
                    # give 230-320 (2 of 7 and 1 of 5 lost on seeds 0 and 1, within it;
                    # docs/results/stop-before-harm.md, "A longer fit"), and the increments
                    # learn from as many dynamics rollouts. Our task only, as the rate.
                    task_counts={"bed_bathing": {"calibration_episodes": 1000,
                                                 "dynamics_episodes": 1000}}),
    # The paper's sizes: Feeding 250 demonstrations, the others 1000; 200 test rollouts.
    "paper": Preset(demos=per_task({"feeding": 250, "bed_bathing": 1000, "scratch_itch": 1000,
                                    "arm_manipulation": 1000}),
                    # Bed bathing and arm manipulation need twice the iterations for a test
                    # success comparable to the study's (the README's policy results).
                    policy_iters=per_task({"feeding": 6000, "bed_bathing": 12000,
                                           "scratch_itch": 6000, "arm_manipulation": 12000}),
                    # Scratch itch executes 2 planned actions per call (closer to contact
                    # feedback; the study's Feeding policy also executed 2).
                    policy_overrides=per_task({"scratch_itch": {"n_action_steps": 2}}),
                    # Only safe successes calibrate: on Feeding 34 of 100 calibration rollouts
                    # were, short of the 38 that alpha 0.05 needs (19 conformal) and of the 41
                    # the combination's alpha/2 needs (39 conformal), hence 200.
                    test_episodes=200, calibration_episodes=200,
                    detector_epochs_scale=1.0, guard_episodes=200, alpha=0.05,
                    calibration_source="rollouts", dynamics_episodes=200,
                    detector_overrides=DETECTOR_OVERRIDES),
}



@dataclass(frozen=True)
class BenchmarkConfig:
    """One run of the pipeline: a preset's sizes, what the command line overrides of them, and
    where the run reads and writes. The fields' defaults are the command line's."""

    preset_name: str = "small"
    # Guarded rollouts per detector on the first N test seeds; None: the preset's.
    guard_episodes: int | None = None
    # Policy rollouts that calibrate (seeds 200000...); None: the preset's. More rollouts give
    # more safe successes, each a smaller share of the false-stop budget.
    calibration_episodes: int | None = None
    # Unlabelled policy rollouts the dynamics-learning kinds learn from (seeds 300000...); None:
    # the preset's.
    dynamics_episodes: int | None = None
    # The false-stop rate every bundle is calibrated to; None: the preset's (the paper's
    # targets are stated at 0.05, the embedded default runs at 0.1).
    alpha: float | None = None
    tasks: tuple[str, ...] = ("feeding",)
    workdir: Path = Path("runs/benchmark")
    report: Path = Path("report")
    stages: str = "all"
    seed: int = 0
    server: str | None = None  # HOST:PORT of a running server; None: start one
    server_bin: str | None = None
    workers: int = 2
    token: str | None = None
    # where the demonstrations come from (`benchmark.sources`): scripted, ppo:<model dir>,
    # teleop:<zarr> or a store's path
    demonstrations: str = "scripted"

    @property
    def preset(self) -> Preset:
        """The preset with the command line's counts, which replace the tasks' own too, and
        its alpha."""
        preset = PRESETS[self.preset_name]
        if self.alpha is not None:
            preset = replace(preset, alpha=self.alpha)
        for count in OVERRIDABLE_COUNTS:
            if getattr(self, count) is not None:
                preset = replace(preset, **{count: getattr(self, count)}, task_counts={
                    task: {c: n for c, n in counts.items() if c != count}
                    for task, counts in preset.task_counts.items()})
        return preset

    def preset_for(self, task: str) -> Preset:
        """What runs on `task`: the preset, its counts for the task, the command line's."""
        return self.preset.for_task(task)

    @property
    def demonstration_source(self):
        """The parsed `demonstrations` (`sources.DemonstrationSource`)."""
        from policystop.benchmark.sources import parse_demonstrations

        return parse_demonstrations(self.demonstrations)

    @property
    def models(self) -> Path:
        return self.workdir / "models"
