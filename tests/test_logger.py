"""The host-side logger on resume: jsonl files cut back to the checkpoint's step, and every
TensorBoard writer restarted behind a purge marker, so a resumed run shows each step once."""

import struct

from tensorboardX.proto import event_pb2

from scaffolder_jax.runtime.logger import Logger, read_jsonl


def read_events(path) -> list:
    """The events of one TFRecord event file (8-byte length, 4-byte CRC, data, 4-byte CRC)."""
    events, data = [], path.read_bytes()
    offset = 0
    while offset < len(data):
        (length,) = struct.unpack("<Q", data[offset:offset + 8])
        payload = data[offset + 12:offset + 12 + length]
        events.append(event_pb2.Event.FromString(payload))
        offset += 12 + length + 4
    return events


def scalars(events) -> list[tuple[int, str, float]]:
    return [(e.step, v.tag, v.simple_value) for e in events for v in e.summary.value]


def test_resume_truncates_jsonl_and_purges_tensorboard_after_the_checkpoint(tmp_path):
    logger = Logger(tmp_path, seeds=(0, 1))
    for step in (10, 20, 30):
        logger.write_metrics(step, [{"loss": step + 0.0}, {"loss": step + 1.0}])
    logger.close()

    resumed = Logger(tmp_path, seeds=(0, 1))
    resumed.truncate_after(20)  # the checkpoint was written at step 20
    assert sorted({r["step"] for r in read_jsonl(tmp_path / "metrics.jsonl")}) == [10, 20]
    resumed.write_metrics(30, [{"loss": 300.0}, {"loss": 301.0}])
    resumed.close()
    assert [(r["step"], r["seed"], r["loss"]) for r in read_jsonl(tmp_path / "metrics.jsonl")] \
        == [(10, 0, 10.0), (10, 1, 11.0), (20, 0, 20.0), (20, 1, 21.0), (30, 0, 300.0),
            (30, 1, 301.0)]

    for name, first_run, second_run in (("seed_1", 31.0, 301.0), ("mean", 30.5, 300.5)):
        files = sorted((tmp_path / "tb" / name).glob("events.*"))
        resumed_files = [f for f in files if "resumed_at_21" in f.name]
        assert len(resumed_files) == 1, files
        events = read_events(resumed_files[0])
        # the marker TensorBoard purges by: a SessionLog START at the first stale step
        starts = [e.step for e in events if e.HasField("session_log")
                  and e.session_log.status == event_pb2.SessionLog.START]
        assert starts == [21]
        assert scalars(events) == [(30, "loss", second_run)]
        older = [s for f in files if f not in resumed_files for s in scalars(read_events(f))]
        assert (30, "loss", first_run) in older  # still on disk, hidden by the marker
        assert (10, "loss", first_run - 20) in older
