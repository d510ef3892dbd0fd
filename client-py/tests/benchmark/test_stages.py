"""The benchmark's stage records: skip what is done, resume what was interrupted, redo what
changed."""

from __future__ import annotations

from policystop.benchmark.stages import Stage, TaskPaths


def make_stage(tmp_path, params):
    paths = TaskPaths(tmp_path / "feeding", tmp_path / "models", "feeding")
    output = paths.root / "out"
    return Stage(paths, "step", params, [output]), output


def test_a_finished_stage_is_skipped(tmp_path):
    stage, output = make_stage(tmp_path, {"n": 1})
    stage.run(lambda: output.mkdir(parents=True))
    calls = []
    stage.run(lambda: calls.append(1))
    assert calls == [] and output.is_dir()


def test_an_interrupted_stage_keeps_its_outputs_to_resume_from(tmp_path):
    stage, output = make_stage(tmp_path, {"n": 1})
    output.mkdir(parents=True)
    (output / "partial").write_text("checkpoint")  # no record: the run was cut short
    seen = []
    stage.run(lambda: seen.append((output / "partial").read_text()))
    assert seen == ["checkpoint"]


def test_a_stage_with_changed_parameters_starts_over(tmp_path):
    stage, output = make_stage(tmp_path, {"n": 1})
    stage.run(lambda: (output.mkdir(parents=True), (output / "old").write_text("n=1")))
    changed, _ = make_stage(tmp_path, {"n": 2})
    seen = []
    changed.run(lambda: seen.append(output.exists()))
    assert seen == [False]  # the old outputs were removed before the rerun
    assert changed.done() is False  # the fake run wrote no output
    output.mkdir()
    assert changed.done()
