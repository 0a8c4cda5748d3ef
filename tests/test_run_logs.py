"""Resuming sets aside the csv rows a killed run logged after its last checkpoint."""

import pytest

from torchrl_dmwm.run_logs import set_aside_rows_after


def write(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{step},{value}\n" for step, value in rows))


def test_rows_after_the_step_move_to_a_side_dir(tmp_path):
    write(tmp_path / "scalars" / "eval" / "return.csv", [(5, 1.0), (10, 2.0), (15, 3.0)])
    write(tmp_path / "scalars" / "kl.csv", [(1, 0.5), (10, 0.25)])
    aside = set_aside_rows_after(tmp_path, 10)
    assert aside == tmp_path / "after_checkpoint_10"
    assert (tmp_path / "scalars" / "eval" / "return.csv").read_text() == "5,1.0\n10,2.0\n"
    assert (aside / "scalars" / "eval" / "return.csv").read_text() == "15,3.0\n"
    assert (tmp_path / "scalars" / "kl.csv").read_text() == "1,0.5\n10,0.25\n"  # untouched
    assert not (aside / "scalars" / "kl.csv").exists()


def test_nothing_to_set_aside(tmp_path):
    assert set_aside_rows_after(tmp_path, 10) is None  # no scalars dir (e.g. first iteration)
    write(tmp_path / "scalars" / "kl.csv", [(1, 0.5)])
    assert set_aside_rows_after(tmp_path, 10) is None
    assert not (tmp_path / "after_checkpoint_10").exists()


def test_a_second_interruption_adds_to_the_side_file(tmp_path):
    log = tmp_path / "scalars" / "kl.csv"
    write(log, [(10, 1.0), (20, 2.0)])
    set_aside_rows_after(tmp_path, 10)
    with log.open("a") as file:
        file.write("30,3.0\n")
    set_aside_rows_after(tmp_path, 10)
    assert log.read_text() == "10,1.0\n"
    assert (tmp_path / "after_checkpoint_10" / "scalars" / "kl.csv").read_text() == (
        "20,2.0\n30,3.0\n"
    )


def test_a_retry_after_a_failed_trim_sets_the_rows_aside_once(tmp_path, monkeypatch):
    import torchrl_dmwm.run_logs as run_logs

    log = tmp_path / "scalars" / "kl.csv"
    write(log, [(10, 1.0), (20, 2.0), (30, 3.0)])
    write_atomic = run_logs.write_text_atomic

    def full_disk(path, text):
        if path == log:
            raise OSError("No space left on device")
        write_atomic(path, text)

    monkeypatch.setattr(run_logs, "write_text_atomic", full_disk)
    with pytest.raises(OSError, match="No space left"):
        set_aside_rows_after(tmp_path, 10)
    assert log.read_text() == "10,1.0\n20,2.0\n30,3.0\n"  # the log as it was
    monkeypatch.setattr(run_logs, "write_text_atomic", write_atomic)
    set_aside_rows_after(tmp_path, 10)
    assert log.read_text() == "10,1.0\n"
    aside = tmp_path / "after_checkpoint_10" / "scalars" / "kl.csv"
    assert aside.read_text() == "20,2.0\n30,3.0\n"


def test_a_row_that_is_not_step_value_raises_and_leaves_the_file(tmp_path):
    log = tmp_path / "scalars" / "kl.csv"
    log.parent.mkdir()
    log.write_text("10,1.0\nstep,value\n20,2.0\n")
    with pytest.raises(ValueError, match=r"kl.csv:2: expected 'step,value'"):
        set_aside_rows_after(tmp_path, 10)
    assert log.read_text() == "10,1.0\nstep,value\n20,2.0\n"


def test_a_torn_last_line_is_set_aside_with_the_later_rows(tmp_path):
    log = tmp_path / "scalars" / "kl.csv"
    log.parent.mkdir()
    log.write_text("10,1.0\n20,2.0\n3")  # killed while writing the step of the next row
    assert set_aside_rows_after(tmp_path, 10) == tmp_path / "after_checkpoint_10"
    assert log.read_text() == "10,1.0\n"
    assert (tmp_path / "after_checkpoint_10" / "scalars" / "kl.csv").read_text() == "20,2.0\n3\n"


def test_a_resumed_tensorboard_log_hides_the_events_after_the_checkpoint(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torchrl.record.loggers import TensorboardLogger

    from torchrl_dmwm.run_logs import purge_tensorboard_after

    killed = TensorboardLogger("logs", log_dir=str(tmp_path))  # checkpoint at 20, killed at 40
    for step in (10, 20, 30, 40):
        killed.log_scalar("eval/return", float(step), step=step)
    killed.experiment.close()
    resumed = TensorboardLogger("logs", log_dir=str(tmp_path))
    purge_tensorboard_after(resumed.experiment, 20)
    for step in (30, 40, 50):
        resumed.log_scalar("eval/return", -float(step), step=step)
    resumed.experiment.close()
    events = EventAccumulator(str(tmp_path / "logs")).Reload().Scalars("eval/return")
    assert [(e.step, e.value) for e in events] == [
        (10, 10),
        (20, 20),
        (30, -30),
        (40, -40),
        (50, -50),
    ]
