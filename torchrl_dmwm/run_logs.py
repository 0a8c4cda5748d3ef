"""Keep a resumed run's scalar logs consistent with its checkpoint.

A run stopped between two checkpoints has logged rows past its last checkpoint; resuming replays
those env steps and would log a second, different value for each of them.

- csv (TorchRL's ``CSVLogger`` appends ``step,value`` rows to ``<log_dir>/scalars/<name>.csv``):
  before resuming, those rows are moved (not deleted) to
  ``<log_dir>/after_checkpoint_<step>/scalars/<name>.csv``.
- tensorboard: the resumed writer starts its event file with a session-start event at the first
  step after the checkpoint, which TensorBoard reads as "hide the events of the earlier files
  from this step on" (what ``SummaryWriter(purge_step=...)`` writes; the events stay on disk).
"""

from __future__ import annotations

from pathlib import Path

from torchrl_dmwm.atomic_files import write_text_atomic


def set_aside_rows_after(log_dir: str | Path, step: int) -> Path | None:
    """Move the csv scalar rows logged after ``step`` out of the run's logs.

    Args:
        log_dir: the csv logger's experiment dir (holds ``scalars/``).
        step: the checkpoint's env-step counter; rows with a larger step are set aside.

    Returns:
        The dir the set-aside rows were written to, ``None`` when there were none.

    A last line without its newline was cut off by the kill: it is set aside as it is (the
    logger would otherwise append the next row to it).

    Raises:
        ValueError: a complete row that is not ``step,value`` (the file is left as it was).
    """
    scalars = Path(log_dir) / "scalars"
    if not scalars.is_dir():
        return None
    aside_dir = Path(log_dir) / f"after_checkpoint_{step}"
    moved = False
    for path in sorted(scalars.rglob("*.csv")):
        kept, later = [], []
        text = path.read_text()
        lines = text.splitlines()
        torn = [lines.pop() + "\n"] if text and not text.endswith("\n") else []
        for number, line in enumerate(lines, start=1):
            head, sep, _ = line.partition(",")
            if not sep or not head.lstrip("-").isdigit():
                raise ValueError(f"{path}:{number}: expected 'step,value', got {line!r}.")
            (later if int(head) > step else kept).append(line + "\n")
        later += torn
        if not later:
            continue
        aside = aside_dir / "scalars" / path.relative_to(scalars)
        aside.parent.mkdir(parents=True, exist_ok=True)
        # a second interrupted resume adds to the same file; a retry after a failed trim (the
        # rows already at its end) does not add them twice
        before = aside.read_text() if aside.is_file() else ""
        if not before.endswith("".join(later)):
            write_text_atomic(aside, before + "".join(later))
        write_text_atomic(path, "".join(kept))  # the log is either the old or the trimmed file
        moved = True
    return aside_dir if moved else None


def purge_tensorboard_after(writer, step: int) -> None:
    """Hide the events an earlier writer logged after ``step`` (TensorBoard's purge).

    Args:
        writer: the resumed run's ``torch.utils.tensorboard.SummaryWriter`` (TorchRL's
            ``TensorboardLogger.experiment``), before it logs anything.
        step: the checkpoint's env-step counter; events at larger steps in the run's earlier
            event files are no longer shown.
    """
    from tensorboard.compat.proto.event_pb2 import Event, SessionLog

    start = Event(step=step + 1, session_log=SessionLog(status=SessionLog.START))
    writer.file_writer.add_event(start)
    writer.flush()
