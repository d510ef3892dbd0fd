"""The benchmark pipeline: the whole chain, resumable, for one or all tasks.

    collect demonstrations -> train the diffusion policy -> roll out test and calibration sets
    -> train and export the six detectors -> calibrate -> start the server -> evaluate through
    ScoreEpisodes -> guarded rollouts through StopCheck -> report

Stages are split in two groups so that a deployment can run them in different places (the Docker
compose benchmark runs `prepare` in one container and `evaluate` in others against the server):

- `prepare`: everything up to calibrated bundles in `<workdir>/models/<task>-<kind>/`,
- `evaluate`: everything that needs the server (it starts one unless `--server` is given).

`policy` runs only the first part of `prepare` (demonstrations, policy, test and calibration
rollouts) and writes the policy report (success rate, kinds of failure, cost of a call) to
`<report>/<task>/policy.{md,json}`, without the detectors.

Every stage records what it was run with (`stages.Stage`), so an interrupted run resumes where it
stopped (collection and policy training also resume inside the stage).

    stages         TaskPaths (a task's files), Stage (the record that skips a finished stage), log
    presets        Preset, PRESETS, BenchmarkConfig (one run: a preset and its overrides), seeds
    pipeline       run(config): the stages in order
    reports        the policy report, the deployment table, summary.{md,json}
    demonstration  the demonstration figure's episode, replayed through StopCheck
"""
