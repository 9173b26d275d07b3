"""The note tables of ``blind_deaf_piano``, made offline from the vendored MIDI file
(docs/tasks.md §5.3, "Blind & Deaf Piano", note tables: the trimming and sampling rules).

``python -m envs_mjx.tasks.piano_music`` reads ``twinkle-twinkle-trimmed.mid`` in
``envs_mjx/data/robopianist`` and writes next to it ``twinkle_goal.npy`` (uint8 (T, 89)) and
``twinkle_fingering.npy`` (int8 (T, 10)); the task reads only these tables. The steps follow
RoboPianist 1.0.10 (``note_seq``, pretty_midi, its own piano roll) without those packages: a small
standard-MIDI reader (running status, meta and sysex events; tempo changes from the first track
only; a note-off closes every open note of its pitch begun on an earlier tick, as pretty_midi
does; notes listed in the order they close), then fingering, trimming and sampling. Times are
computed in the same floating-point order as those packages, so frame boundaries fall where
theirs do.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import sys

import numpy as np

from envs_mjx import assets

DATA_DIR = assets.ROBOPIANIST_DIR
MIDI_FILE = DATA_DIR / "twinkle-twinkle-trimmed.mid"
GOAL_FILE = DATA_DIR / "twinkle_goal.npy"
FINGERING_FILE = DATA_DIR / "twinkle_fingering.npy"

CONTROL_DT = 0.05            # s per control step (20 Hz)
NUM_KEYS = 88
LOWEST_PITCH = 21            # MIDI pitch of key 0 (A0)
SUSTAIN_CONTROL = 64         # the sustain pedal's MIDI control number
SUSTAIN_ON = 64              # control values from here up press the pedal
DEFAULT_TEMPO = 500_000      # microseconds per quarter note (120 bpm) until a tempo event

# RoboPianist's fingering of Twinkle Twinkle (Rousseau), one number per note in order of start
# time: 0-4 right hand thumb to little finger, 5-9 the left hand's.
FINGERING = (1, 9, 5, 0, 3, 6, 3, 8, 4, 5, 4, 8, 3, 6, 4, 8, 3, 5, 3, 6, 5, 2, 6, 2, 1, 8, 2,
             1, 2, 1, 6, 2, 0, 9)


@dataclasses.dataclass
class Note:
    pitch: int
    velocity: int
    start: float             # s
    end: float
    finger: int = -1


@dataclasses.dataclass(frozen=True)
class Pedal:
    time: float              # s
    value: int


# --------------------------------------------------------------------------------------------
# Reading a standard MIDI file
# --------------------------------------------------------------------------------------------


def _variable_length(data: bytes, pos: int) -> tuple[int, int]:
    value = 0
    while True:
        byte = data[pos]
        pos += 1
        value = (value << 7) | (byte & 0x7F)
        if byte < 0x80:
            return value, pos


# Data bytes that follow each channel-message status (high nibble).
_CHANNEL_DATA_BYTES = {0x8: 2, 0x9: 2, 0xA: 2, 0xB: 2, 0xC: 1, 0xD: 1, 0xE: 2}


def read_track(data: bytes) -> list[tuple[int, int, bytes]]:
    """(absolute tick, status byte, payload) of every event of one track chunk; meta events get
    status 0xFF and a payload starting with their type byte."""
    events, pos, tick, running = [], 0, 0, None
    while pos < len(data):
        delta, pos = _variable_length(data, pos)
        tick += delta
        status = data[pos]
        if status == 0xFF:
            meta_type = data[pos + 1]
            length, pos = _variable_length(data, pos + 2)
            events.append((tick, status, bytes([meta_type]) + data[pos:pos + length]))
            pos += length
            running = None
        elif status in (0xF0, 0xF7):
            length, pos = _variable_length(data, pos + 1)
            pos += length
            running = None
        else:
            if status >= 0x80:
                pos += 1
                running = status
            elif running is None:
                raise ValueError(f"MIDI data byte 0x{status:02x} without a running status")
            count = _CHANNEL_DATA_BYTES[running >> 4]
            events.append((tick, running, data[pos:pos + count]))
            pos += count
    return events


def read_midi(data: bytes) -> tuple[int, list[list[tuple[int, int, bytes]]]]:
    """(ticks per quarter note, the events of each track)."""
    if data[:4] != b"MThd":
        raise ValueError("not a standard MIDI file (no MThd header)")
    header_length = int.from_bytes(data[4:8], "big")
    division = int.from_bytes(data[12:14], "big")
    if division & 0x8000:
        raise ValueError("SMPTE time division is not supported")
    tracks, pos = [], 8 + header_length
    while pos + 8 <= len(data):
        kind, length = data[pos:pos + 4], int.from_bytes(data[pos + 4:pos + 8], "big")
        if kind == b"MTrk":
            tracks.append(read_track(data[pos + 8:pos + 8 + length]))
        pos += 8 + length
    return division, tracks


def tick_times(division: int, first_track, max_tick: int) -> np.ndarray:
    """Seconds at every tick 0..max_tick, from the first track's tempo events."""
    scales = [(0, 60.0 / ((6e7 / DEFAULT_TEMPO) * division))]
    for tick, status, payload in first_track:
        if status == 0xFF and payload[0] == 0x51:
            scale = 60.0 / ((6e7 / int.from_bytes(payload[1:4], "big")) * division)
            if tick == 0:
                scales = [(0, scale)]
            elif scale != scales[-1][1]:
                scales.append((tick, scale))
    times = np.zeros(max_tick + 1)
    start_time = 0.0
    for i, (start_tick, scale) in enumerate(scales):
        end_tick = scales[i + 1][0] if i + 1 < len(scales) else max_tick
        if start_tick > max_tick:
            break
        times[start_tick:end_tick + 1] = start_time + scale * np.arange(end_tick + 1 - start_tick)
        start_time = times[min(end_tick, max_tick)]
    return times


def notes_and_pedal(path: pathlib.Path) -> tuple[list[Note], list[Pedal]]:
    """The notes (in the order they close) and sustain events (in file order) of a single-part
    MIDI file."""
    division, tracks = read_midi(path.read_bytes())
    max_tick = max((event[0] for track in tracks for event in track), default=0)
    times = tick_times(division, tracks[0] if tracks else [], max_tick)
    notes, pedal, parts = [], [], set()
    for track_index, track in enumerate(tracks):
        open_notes: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for tick, status, payload in track:
            kind, channel = status >> 4, status & 0x0F
            if kind == 0x9 and payload[1] > 0:
                open_notes.setdefault((channel, payload[0]), []).append((tick, payload[1]))
                parts.add((track_index, channel))
            elif kind == 0x8 or kind == 0x9:
                begun = open_notes.pop((channel, payload[0]), [])
                closing = [(start, velocity) for start, velocity in begun if start != tick]
                same_tick = [(start, velocity) for start, velocity in begun if start == tick]
                notes.extend(Note(payload[0], velocity, float(times[start]), float(times[tick]))
                             for start, velocity in closing)
                if closing and same_tick:   # a note begun on this very tick stays open
                    open_notes[(channel, payload[0])] = same_tick
            elif kind == 0xB and payload[0] == SUSTAIN_CONTROL:
                pedal.append(Pedal(float(times[tick]), payload[1]))
    if len(parts) > 1:
        raise ValueError(f"{path.name} has notes on {len(parts)} (track, channel) parts; this "
                         f"reader handles single-part files only")
    return notes, pedal


# --------------------------------------------------------------------------------------------
# Fingering, trimming, sampling
# --------------------------------------------------------------------------------------------


def assign_fingering(notes: list[Note], fingering) -> None:
    if len(fingering) != len(notes):
        raise ValueError(f"{len(fingering)} fingering numbers for {len(notes)} notes")
    for note, finger in zip(sorted(notes, key=lambda n: n.start), fingering):
        note.finger = int(finger)


def trim_silence(notes: list[Note], pedal: list[Pedal]) -> tuple[list[Note], list[Pedal], float]:
    """The span from the first listed note's start to the last listed note's end, shifted to
    time 0: (notes sorted by start, sustain events, duration)."""
    start, end = notes[0].start, notes[-1].end
    kept, duration = [], 0.0
    for note in sorted(notes, key=lambda n: n.start):
        if note.start < start:
            continue
        if note.start >= end:
            break
        kept.append(dataclasses.replace(note, start=note.start - start,
                                        end=min(note.end, end) - start))
        duration = max(duration, kept[-1].end)
    before, inside = None, []
    for event in sorted(pedal, key=lambda e: e.time):
        if event.time <= start:
            before = event
        elif event.time < end:
            inside.append(Pedal(event.time - start, event.value))
        elif event.time > end:
            break
    carried = [Pedal(0.0, before.value)] if before is not None else []
    return kept, carried + inside, duration


def tables(notes: list[Note], pedal: list[Pedal], duration: float,
           dt: float = CONTROL_DT) -> tuple[np.ndarray, np.ndarray]:
    """The goal (T, 89) and fingering (T, 10) tables of trimmed notes (docs/tasks.md §5.3)."""
    fps = 1 / dt
    frames = int(duration * fps + 1)
    down = np.zeros((frames, 128), bool)
    onset = np.zeros((frames, 128), bool)
    finger = np.full((frames, 128), -1, np.int64)
    for note in sorted(notes, key=lambda n: n.start):
        first = int(note.start * fps)
        last = max(first + 1, int(math.ceil(note.end * fps)))
        down[first:last, note.pitch] = True
        onset[first:first + 1, note.pitch] = True
        finger[first:last, note.pitch] = note.finger
    struck_again = np.zeros_like(down)
    struck_again[1:] = down[:-1] & onset[1:]
    goal_keys = down & ~struck_again

    goal = np.zeros((frames, NUM_KEYS + 1), np.uint8)
    fingering = np.full((frames, 10), -1, np.int8)
    for t, pitch in zip(*np.nonzero(goal_keys)):
        key = pitch - LOWEST_PITCH
        if not 0 <= key < NUM_KEYS:
            raise ValueError(f"MIDI pitch {pitch} is outside the 88-key piano")
        goal[t, key] = 1
        f = finger[t, pitch]
        if f >= 0:
            if fingering[t, f] >= 0:
                raise ValueError(f"finger {f} is given two keys at step {t}")
            fingering[t, f] = key

    event = np.zeros(frames, np.int64)   # control value + 1 of the frame's last event, 0 = none
    for e in pedal:
        frame = int(e.time * fps)
        if frame < frames:
            event[frame] = e.value + 1
    sustain = 0
    for t in range(frames):
        if event[t]:
            sustain = int(event[t] - 1 >= SUSTAIN_ON)
        goal[t, NUM_KEYS] = sustain
    return goal, fingering


def build_tables(midi_file: pathlib.Path = MIDI_FILE,
                 fingering=FINGERING) -> tuple[np.ndarray, np.ndarray]:
    notes, pedal = notes_and_pedal(midi_file)
    assign_fingering(notes, fingering)
    return tables(*trim_silence(notes, pedal))


def main() -> int:
    goal, fingering = build_tables()
    np.save(GOAL_FILE, goal)
    np.save(FINGERING_FILE, fingering)
    print(f"wrote {GOAL_FILE.name} {goal.shape} and {FINGERING_FILE.name} {fingering.shape} "
          f"to {DATA_DIR}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
