"""The `policystop` subcommands, one module per group, wired together by `policystop.cli`.

Each module's `register(subparsers)` adds its subcommands; each subcommand sets `func(args)`,
which translates the parsed arguments into library calls, prints, and returns the exit status.
Only this package parses arguments.

    sim         collect, render-episode, sim-benchmark
    policy      train-policy, rollout, policy-benchmark
    detectors   train-detectors, calibrate
    evaluate    evaluate
    benchmark   benchmark
"""
