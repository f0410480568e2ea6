"""Fuzzing the env and every file the project reads: ``python -m benchmarks.fuzz [--profile quick|long]``.

Two halves, each with an oracle that needs no hand-written expected values:

- **Env**: seeded random configs over the grid (scene, mode, predictor, action and observation type,
  frame, guidance, small sizes) and random action sequences, extreme and invalid ones included.
  Every observation must lie in the observation space and be finite, every reward and info number
  finite; an invalid action (NaN, inf, wrong shape or dtype) must be refused with a ValueError that
  leaves the episode as it was; the same seed and actions must give the same episode, step for
  step, in a fresh env.
- **Files**: for each kind of file the project reads (`KINDS`: SDD annotations, scales, processed
  CSV/TXT, H_SDD, semantic masks, ETH/UCY, manifests, window caches, Di-Long checkpoints, SB3
  policy files), a valid file is damaged (truncation, bit flips, UTF-16 / latin-1, numeric fields
  replaced by strings, NaN, huge or negative values, JSON / YAML values of the wrong type, ...) and
  the real entry point is run (the ``dilong`` CLI through `benchmarks.cli.main.main` where one reads
  the file, else the library loader the CLI calls). Each damaged file must give: a refusal (exit
  status 2, or the ValueError / DataError / FileNotFoundError the CLI turns into it) in one line
  naming the file; or the undamaged file's result, bit for bit; or, for raw data files only, a
  different result that is still sane (a digit changed to another digit). Never another exception
  (a traceback), never a different number from a checksummed artefact, and no other file changed.

``--profile quick`` (default) runs in about a minute; ``--profile long`` runs >= 100,000 env steps
and >= 10,000 damaged files. Counts per kind are printed and written atomically to
``benchmarks/results/fuzz.json`` (``--out``); the exit status is 1 if anything failed. Every failure
names its kind, seed, trial and damage, so ``run_kind(kind, trials, seed)`` reproduces it.
The test suite (``tests/test_fuzz_*.py``) runs the same generators with small counts.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import hashlib
import io
import json
import logging
import math
import os
import random
import re
import shutil
import struct
import sys
import tempfile
import time
import traceback
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

PROFILES: dict[str, dict[str, int]] = {
    "quick": {"env_steps": 3_000, "files": 600},
    "long": {"env_steps": 100_000, "files": 10_000},
}
SDD_VIDEO = "hyang/video9"  # the smallest real annotations.txt (231 kB)
LONG_CSV = "sdd_processed/ynet_pickles_pixels/test_longterm.csv"
SHORT_DIR = "sdd_processed/ynet_trajnet_split_socialvae_metres"
TRAJNET_FILE = "hyang_8.txt"  # a small real TrajNet test file (9 kB)
ETH_FILE = "biwi_hotel.txt"
LONG_CSV_WINDOWS = 40  # windows of the real long-term CSV kept (35 rows each): a valid, faster file


# =========================================================================== outcomes
@dataclass
class Tally:
    """Counts of one kind (or of the env half): what was tried and how each try ended."""

    tried: int = 0
    refused: int = 0  # refused cleanly: one line naming the file
    identical: int = 0  # the undamaged file's result, bit for bit
    different: int = 0  # raw data only: another, still sane result
    failed: int = 0
    failures: list[str] = field(default_factory=list)
    steps: int = 0  # env half: env steps taken

    def add(self, status: str, detail: str = "") -> None:
        self.tried += 1
        if status == "FAILED":
            self.failed += 1
            if len(self.failures) < 200:
                self.failures.append(detail)
        else:
            setattr(self, status, getattr(self, status) + 1)

    def merge(self, other: Tally) -> None:
        for name in ("tried", "refused", "identical", "different", "failed", "steps"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.failures += other.failures[: max(0, 200 - len(self.failures))]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def fingerprint(obj: Any) -> str:
    """A digest of a result: arrays by dtype, shape and bytes; mappings by sorted key; floats exactly."""
    h = hashlib.sha256()
    _feed(h, obj)
    return h.hexdigest()


def _feed(h: Any, obj: Any) -> None:
    if hasattr(obj, "detach"):  # a torch tensor
        obj = obj.detach().cpu().contiguous().numpy()
    if isinstance(obj, np.ndarray):
        h.update(f"A{obj.dtype.str}{obj.shape}".encode())
        h.update(np.ascontiguousarray(obj).tobytes())
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)}".encode())
        for key in sorted(obj, key=repr):
            _feed(h, key)
            _feed(h, obj[key])
    elif isinstance(obj, list | tuple):
        h.update(f"L{len(obj)}".encode())
        for item in obj:
            _feed(h, item)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(type(obj).__name__.encode())
        _feed(h, dataclasses.asdict(obj))
    elif isinstance(obj, float | np.floating):
        h.update(b"F" + struct.pack("<d", float(obj)))
    else:
        h.update(f"{type(obj).__name__}:{obj!r}".encode())


def non_finite(obj: Any, where: str = "") -> str | None:
    """Where a nested result holds a NaN or infinite number (None: nowhere)."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return None
    if isinstance(obj, int | float | np.number):
        return None if math.isfinite(float(obj)) else f"{where or 'value'} is {obj}"
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "fc" and not np.isfinite(obj).all():
            return f"{where or 'array'} has non-finite values"
        return None
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, list | tuple):
        items = enumerate(obj)
    else:
        return None
    for key, value in items:
        found = non_finite(value, f"{where}.{key}" if where else str(key))
        if found:
            return found
    return None


def _traceback_tail(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else ""
    text = str(exc).replace("\n", " | ")
    return f"{type(exc).__name__}: {text[:200]}{where}"


# =========================================================================== entry points
#: What the ``dilong`` command turns into one plain sentence and exit status 2.
def cli_errors() -> tuple[type[BaseException], ...]:
    from predictors.data.errors import DataError

    return (DataError, ValueError, FileNotFoundError)


@contextlib.contextmanager
def quiet_fd2(enabled: bool = True) -> Iterator[None]:
    """Silence C libraries that write to file descriptor 2 (libpng's "CRC error" lines)."""
    if not enabled:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``dilong ARGV`` in this process: (exit status, stdout, stderr). Exceptions propagate."""
    from benchmarks.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main(argv)
    return status, out.getvalue(), err.getvalue()


def message_problem(message: str, names: tuple[str, ...]) -> str | None:
    """Why a refusal message breaks the contract (None: one line that names one of ``names``)."""
    text = message.strip()
    if not text:
        return "an empty error message"
    if "\n" in text:
        return f"a message of {text.count(chr(10)) + 1} lines: {text[:300]!r}"
    if "Traceback" in text:
        return "a traceback in the message"
    if not any(name in text for name in names):
        return f"a message that does not name {' or '.join(names)}: {text[:300]!r}"
    return None


# =========================================================================== damage
@dataclass(frozen=True)
class Damage:
    """A damaged copy of a file. ``must_refuse``: no reader may accept it (unless the result is
    identical); ``edit``: a consistent edit (re-signed, or a value of the wrong type in a file without
    a checksum), where a different result is fine if it is sane."""

    data: bytes
    what: str
    must_refuse: bool = False
    edit: bool = False
    where: str | None = None  # a word a refusal must also hold ("line": it must name the line)


Maker = Callable[[bytes, random.Random], Damage]


def _positions(rng: random.Random, size: int, k: int) -> list[int]:
    return sorted(rng.randrange(size) for _ in range(k))


def flip_bits(data: bytes, rng: random.Random) -> Damage:
    k = rng.choice((1, 1, 1, 2, 3, 8))
    out = bytearray(data)
    spots = []
    for pos in _positions(rng, len(data), k):
        bit = rng.randrange(8)
        out[pos] ^= 1 << bit
        spots.append(f"{pos}.{bit}")
    return Damage(bytes(out), f"flip bit(s) {', '.join(spots)} (byte.bit)")


def truncate(data: bytes, rng: random.Random) -> Damage:
    n = rng.randrange(len(data))
    return Damage(data[:n], f"truncate to {n} of {len(data)} bytes")


def empty(data: bytes, rng: random.Random) -> Damage:
    return Damage(b"", "empty file", must_refuse=True)


def zero_block(data: bytes, rng: random.Random) -> Damage:
    n = rng.choice((1, 4, 16, 64, 512))
    pos = rng.randrange(len(data))
    out = data[:pos] + bytes(min(n, len(data) - pos)) + data[pos + n :]
    return Damage(out, f"zero {n} bytes at {pos}")


def random_block(data: bytes, rng: random.Random) -> Damage:
    n = rng.choice((1, 4, 16, 64))
    pos = rng.randrange(len(data))
    junk = bytes(rng.randrange(256) for _ in range(min(n, len(data) - pos)))
    return Damage(data[:pos] + junk + data[pos + len(junk) :], f"overwrite {len(junk)} random bytes at {pos}")


def delete_block(data: bytes, rng: random.Random) -> Damage:
    n = rng.choice((1, 2, 16, 256))
    pos = rng.randrange(len(data))
    return Damage(data[:pos] + data[pos + n :], f"delete {n} bytes at {pos}")


def insert_bytes(data: bytes, rng: random.Random) -> Damage:
    junk = rng.choice((b"\x00", b"\xff", b"\n", b" ", b",", b'"', b"\t", bytes([rng.randrange(256)])))
    pos = rng.randrange(len(data) + 1)
    return Damage(data[:pos] + junk + data[pos:], f"insert {junk!r} at {pos}")


def append_garbage(data: bytes, rng: random.Random) -> Damage:
    junk = rng.choice(
        (b"\x00" * 8, b"garbage", b"\n\n", b"PK\x05\x06", bytes(rng.randrange(256) for _ in range(9)))
    )
    return Damage(data + junk, f"append {junk!r}")


BYTE_DAMAGE: tuple[Maker, ...] = (
    flip_bits,
    flip_bits,
    flip_bits,
    truncate,
    truncate,
    empty,
    zero_block,
    random_block,
    delete_block,
    insert_bytes,
    append_garbage,
)


# --------------------------------------------------------------------------- text
def utf16(data: bytes, rng: random.Random) -> Damage:
    codec = rng.choice(("utf-16", "utf-16-le", "utf-16-be"))
    return Damage(data.decode("utf-8").encode(codec), f"re-encoded as {codec}", must_refuse=True)


NON_ASCII = ("é", "ü", "ß", "°", "µ", "ñ", "\u00a0")


def latin1(data: bytes, rng: random.Random) -> Damage:
    """A non-ASCII character at a random place, the whole file in latin-1 (not UTF-8)."""
    text = data.decode("utf-8")
    pos = rng.randrange(len(text) + 1)
    char = rng.choice(NON_ASCII)
    return Damage(
        (text[:pos] + char + text[pos:]).encode("latin-1"),
        f"latin-1 with {char!r} at {pos}",
        must_refuse=True,
    )


def utf8_bom(data: bytes, rng: random.Random) -> Damage:
    return Damage(b"\xef\xbb\xbf" + data, "a UTF-8 byte-order mark in front")


def line_endings(data: bytes, rng: random.Random) -> Damage:
    if b"\r\n" in data:
        return Damage(data.replace(b"\r\n", b"\n"), "CRLF line ends made LF")
    return Damage(data.replace(b"\n", b"\r\n"), "LF line ends made CRLF")


def _lines(data: bytes) -> list[bytes]:
    return data.split(b"\n")


def delete_line(data: bytes, rng: random.Random) -> Damage:
    lines = _lines(data)
    i = rng.randrange(len(lines))
    return Damage(b"\n".join(lines[:i] + lines[i + 1 :]), f"delete line {i + 1}")


def duplicate_line(data: bytes, rng: random.Random) -> Damage:
    lines = _lines(data)
    i = rng.randrange(len(lines))
    return Damage(b"\n".join(lines[: i + 1] + lines[i:]), f"duplicate line {i + 1}")


def swap_lines(data: bytes, rng: random.Random) -> Damage:
    lines = _lines(data)
    i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
    lines[i], lines[j] = lines[j], lines[i]
    return Damage(b"\n".join(lines), f"swap lines {i + 1} and {j + 1}")


def blank_line(data: bytes, rng: random.Random) -> Damage:
    lines = _lines(data)
    i = rng.randrange(len(lines) + 1)
    blank = rng.choice((b"", b"   ", b"\t"))
    return Damage(
        b"\n".join([*lines[:i], blank, *lines[i:]]), f"insert blank line {blank!r} before line {i + 1}"
    )


TEXT_DAMAGE: tuple[Maker, ...] = (
    utf16,
    latin1,
    utf8_bom,
    line_endings,
    delete_line,
    duplicate_line,
    swap_lines,
    blank_line,
)

#: Values a numeric field is replaced by.
FIELD_VALUES = (
    "abc",
    "",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "Infinity",
    "1e30",
    "-1e30",
    "1e308",
    "-1",
    "-7",
    "0",
    "2",
    "1.5",
    "-0.5",
    "99999999999999999999",
    "9007199254740993",
    "0x1A",
    "1_000",
    "+3",
    "1e3",
    "3.0",
    "--1",
    "１２",
    "1,5",
    "None",
    "true",
)


def _as_float(value: str) -> float | None:
    try:
        return float(value)
    except ValueError:
        return None


def field_must_refuse(kind: str, value: str, allowed: tuple[str, ...] = ()) -> bool:
    """Whether a field of this kind holding ``value`` makes the file invalid for every reader.

    Conservative: a value a lenient but correct reader could take (``1e3`` for an integer, ``+3``,
    Unicode digits) is not counted as invalid.
    """
    if kind == "label" or kind == "name":
        return value not in allowed
    number = _as_float(value)
    if number is None or not math.isfinite(number):
        return True
    if kind == "float":
        return False
    if kind == "positive":
        return number <= 0
    if not number.is_integer() or abs(number) >= 2**53:
        return True
    if kind == "id":
        return number < 0
    if kind == "flag":
        return number not in (0.0, 1.0)
    return False  # "int"


@dataclass(frozen=True)
class FieldSpec:
    """Which lines of a text file are records, how they split and what each column holds."""

    sep: bytes | None  # None: any whitespace
    columns: tuple[tuple[str, str], ...]  # (name, kind): kind in int, id, flag, float, positive, label, name
    skip_lines: int = 0  # header lines
    allowed: tuple[str, ...] = ()  # values of a label/name column
    line_filter: Callable[[list[bytes]], bool] | None = None  # records whose fields count (H_SDD: version A)


def field_damage(spec: FieldSpec) -> Maker:
    """Replace one field of one record by a value of `FIELD_VALUES` (or a wrong label)."""

    def make(data: bytes, rng: random.Random) -> Damage:
        lines = _lines(data)
        records = [i for i in range(spec.skip_lines, len(lines)) if lines[i].strip()]
        i = rng.choice(records)
        raw = lines[i]
        cr = raw.endswith(b"\r")
        body = raw[:-1] if cr else raw
        parts = re.split(rb"(\s+)", body) if spec.sep is None else body.split(spec.sep)
        fields = parts[0::2] if spec.sep is None else parts
        col = rng.randrange(min(len(fields), len(spec.columns)))
        name, kind = spec.columns[col]
        if kind in ("label", "name"):
            value = rng.choice(
                ('"Alien"', "Pedestrian", '""', "abc", "", '"Biker"', "x_1", *spec.allowed[:3])
            )
        else:
            value = rng.choice(FIELD_VALUES)
        counted = spec.line_filter is None or spec.line_filter(fields)
        must = counted and field_must_refuse(kind, value, spec.allowed)
        fields[col] = value.encode("utf-8")
        if spec.sep is None:
            parts[0::2] = fields
            new = b"".join(parts)
        else:
            new = spec.sep.join(fields)
        lines[i] = new + (b"\r" if cr else b"")
        what = f"line {i + 1} field {name} = {value!r}"
        return Damage(b"\n".join(lines), what, must_refuse=must, where="line")

    return make


# --------------------------------------------------------------------------- JSON and YAML
ODD_VALUES: tuple[Any, ...] = (
    None,
    True,
    False,
    0,
    -1,
    1.5,
    -1e308,
    1e308,
    10**30,
    float("nan"),
    float("inf"),
    float("-inf"),
    "",
    "x",
    "1.0",
    [],
    {},
    [1, 2],
    {"a": 1},
    "\u00e9",
    -0.0,
)


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path (tuple of keys / indices) to a node below the root."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for key, value in items:
        out.append((*prefix, key))
        out += _paths(value, (*prefix, key))
    return out


def mutate_tree(doc: Any, rng: random.Random, skip: Callable[[tuple], bool] | None = None) -> tuple[Any, str]:
    """A deep copy of a JSON-like document with one node replaced, deleted, renamed or added."""
    doc = copy.deepcopy(doc)
    paths = [p for p in _paths(doc) if skip is None or not skip(p)]
    path = rng.choice(paths)
    parent = doc
    for key in path[:-1]:
        parent = parent[key]
    key = path[-1]
    op = rng.choice(("replace", "replace", "replace", "delete", "rename", "add", "stringify"))
    where = "/".join(map(str, path))
    if op == "delete":
        del parent[key]
        return doc, f"delete {where}"
    if op == "rename" and isinstance(parent, dict):
        parent[f"{key}_"] = parent.pop(key)
        return doc, f"rename {where} to {key}_"
    if op == "add" and isinstance(parent, dict):
        parent["unexpected_key"] = rng.choice(ODD_VALUES)
        return doc, f"add unexpected_key beside {where}"
    if op == "stringify" and isinstance(parent[key], int | float) and not isinstance(parent[key], bool):
        parent[key] = str(parent[key])
        return doc, f"{where} as a string"
    value = rng.choice(ODD_VALUES)
    parent[key] = copy.deepcopy(value)
    return doc, f"{where} = {value!r}"


def json_bytes(doc: Any) -> bytes:
    return (json.dumps(doc, indent=2) + "\n").encode("utf-8")


# --------------------------------------------------------------------------- PNG
def png_chunks(data: bytes) -> list[tuple[int, bytes, bytes]]:
    """(offset, type, payload) of each chunk of a PNG."""
    out, pos = [], 8
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        out.append((pos, kind, data[pos + 8 : pos + 8 + length]))
        pos += 12 + length
    return out


def png_with_chunk(data: bytes, index: int, payload: bytes) -> bytes:
    """The PNG with chunk ``index``'s payload replaced and its CRC recomputed (a consistent edit)."""
    chunks = png_chunks(data)
    pos, kind, old = chunks[index]
    crc = struct.pack(">I", zlib.crc32(kind + payload) & 0xFFFFFFFF)
    return data[:pos] + struct.pack(">I", len(payload)) + kind + payload + crc + data[pos + 12 + len(old) :]


# =========================================================================== file kinds
class FileKind:
    """One kind of file: a valid copy in a private root, its entry point, its result and its damage."""

    name = "?"
    checksummed = False  # a different result is never acceptable (except for consistent edits)
    may_refuse = True  # the window cache must rebuild a damaged entry, never refuse it
    text = True
    needs_data = False
    entry = "?"  # the entry point, in words (for the report)

    def __init__(self, base: Path, data_root: Path | None):
        self.data_root = data_root
        self.root = base / self.name
        self.out = base / f"{self.name}-out"
        self.baseline: str | None = None
        self.original = b""

    # to override -------------------------------------------------------
    def build(self) -> Path:
        """Write the valid files under ``self.root``; return the one to damage."""
        raise NotImplementedError

    def call(self) -> tuple[str, Any]:
        """Run the entry point: ("ok", result) or ("refused", message). Other exceptions propagate."""
        raise NotImplementedError

    def makers(self) -> tuple[Maker, ...]:
        return BYTE_DAMAGE + (TEXT_DAMAGE if self.text else ())

    def sane(self, result: Any) -> str | None:
        """Why a different, accepted result cannot be right (None: it may be)."""
        return non_finite(result)

    def names(self) -> tuple[str, ...]:
        """What a refusal must name."""
        return (self.target.name,)

    def after_trial(self) -> None:
        """Undo what one trial's entry point left behind (its output files, say)."""

    # shared -------------------------------------------------------------
    def prepare(self) -> None:
        if self.root.exists():
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True)
        self.out.mkdir(parents=True, exist_ok=True)
        self.target = self.build()
        self.original = self.target.read_bytes()
        status, result = self.call()
        if status != "ok":
            raise RuntimeError(f"fuzz kind {self.name}: the undamaged file is refused: {result}")
        self.baseline = fingerprint(result)
        self.after_trial()

    def library(self, fn: Callable[[], Any]) -> tuple[str, Any]:
        """A library entry point under the CLI's contract: its refusals as ("refused", message)."""
        try:
            return "ok", fn()
        except cli_errors() as exc:
            return "refused", str(exc)

    def cli(self, argv: list[str], json_out: Path | None = None) -> tuple[str, Any]:
        """A ``dilong`` command: exit 0 -> its JSON output; 2 -> its message; else an AssertionError."""
        previous = b'{"previous": "run"}\n'
        if json_out is not None:
            json_out.write_bytes(previous)  # an earlier run's output: a refused run must leave it
        status, _, err = run_cli(argv)
        if status == 0:
            return "ok", json.loads(json_out.read_text()) if json_out is not None else None
        if status != 2:
            raise AssertionError(f"exit status {status}: {err.strip()[:300]!r}")
        if json_out is not None and json_out.read_bytes() != previous:
            raise AssertionError(f"a refused run changed its --json output {json_out.name}")
        lines = err.splitlines()
        if len(lines) != 1 or not lines[0].startswith("dilong: error: "):
            raise AssertionError(f"exit 2 with stderr {err[:400]!r}, not one 'dilong: error: ...' line")
        return "refused", lines[0]


def tree_digest(root: Path, skip: Path | None = None) -> dict[str, str]:
    """sha256 of every file under ``root`` (but ``skip``), by relative path."""
    out = {}
    for path in sorted(root.rglob("*")):
        if path.is_file() and path != skip:
            out[path.relative_to(root).as_posix()] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def run_trial(kind: FileKind, rng: random.Random) -> tuple[str, str]:
    """Damage the kind's file once, run its entry point, judge the outcome: (status, description)."""
    maker = rng.choice(kind.makers())
    damage = maker(kind.original, rng)
    label = f"{kind.name}: {damage.what}"
    before = tree_digest(kind.root, skip=kind.target)
    kind.target.write_bytes(damage.data)
    verdict: tuple[str, str]
    try:
        try:
            status, value = kind.call()
        except Exception as exc:  # a traceback where one sentence was due
            verdict = ("FAILED", f"{label} -> {_traceback_tail(exc)}")
        else:
            verdict = judge(kind, damage, status, value, label)
    finally:
        kind.target.write_bytes(kind.original)
        kind.after_trial()
    after = tree_digest(kind.root, skip=kind.target)
    if after != before and verdict[0] != "FAILED":
        changed = sorted(set(before.items()) ^ set(after.items()))
        verdict = ("FAILED", f"{label} -> other files changed: {changed[:3]}")
    return verdict


def judge(kind: FileKind, damage: Damage, status: str, value: Any, label: str) -> tuple[str, str]:
    if status == "refused":
        if not kind.may_refuse:
            return "FAILED", f"{label} -> refused ({value[:200]!r}) where it must be rebuilt"
        problem = message_problem(value, kind.names())
        if problem:
            return "FAILED", f"{label} -> {problem}"
        if damage.where and not re.search(rf"\b{damage.where}\b", value):
            return "FAILED", f"{label} -> a message that does not name the {damage.where}: {value[:300]!r}"
        return "refused", label
    if fingerprint(value) == kind.baseline:
        return "identical", label
    if damage.must_refuse:
        return "FAILED", f"{label} -> accepted, with a different result"
    if kind.checksummed and not damage.edit:
        return "FAILED", f"{label} -> a silently different result from a checksummed file"
    try:
        problem = kind.sane(value)
    except Exception as exc:  # the file was accepted, but using what it gave crashes
        return "FAILED", f"{label} -> accepted, then using it raised {_traceback_tail(exc)}"
    if problem:
        return "FAILED", f"{label} -> accepted with an impossible result: {problem}"
    return "different", label


# --------------------------------------------------------------------------- raw data kinds
def _copy(src: Path, dst: Path) -> Path:
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(src.read_bytes())  # not shutil.copy: the shared data is read-only, the copy must not be
    return dst


def _summary_sane(summary: Any) -> str | None:
    problem = non_finite(summary)
    if problem:
        return problem
    for scene, entry in summary.items():
        for key in ("pedestrian_tracks", "windows_long", "windows_short"):
            value = entry.get(key)
            if value is not None and not (isinstance(value, int) and value >= 0):
                return f"{scene} {key} = {value!r}"
        if any(not (isinstance(n, int) and n >= 0) for n in entry.get("agents_by_class", {}).values()):
            return f"{scene} agents_by_class = {entry['agents_by_class']}"
        mpp = entry.get("meters_per_pixel")
        if mpp is not None and not mpp > 0:
            return f"{scene} meters_per_pixel = {mpp}"
    return None


class _SummaryKind(FileKind):
    """A raw data file read by ``dilong data summary``; on success the loaded data is compared too
    (the summary's counts alone would hide a changed or non-finite coordinate)."""

    needs_data = True
    dataset = "sdd"

    @property
    def entry(self) -> str:  # type: ignore[override]
        return f"dilong data summary --dataset {self.dataset}"

    def call(self) -> tuple[str, Any]:
        out = self.out / "summary.json"
        argv = ["data", "summary", "--dataset", self.dataset, "--data-root", str(self.root), "--quiet"]
        status, summary = self.cli([*argv, "--json", str(out)], out)
        if status != "ok":
            return status, summary
        return "ok", {"summary": summary, "data": self.data()}

    def data(self) -> Any:
        """What the readers loaded (the same readers the command ran)."""
        from predictors.data import sdd_processed

        if self.dataset == "sdd":
            return _scene_data(f"sdd:{SDD_VIDEO}", self.root)
        splits = [(s, sp) for s in ("long", "short") for sp in sdd_processed.available_splits(self.root, s)]
        return {f"{s}/{sp}": sdd_processed.read_split(self.root, s, sp).to_arrays() for s, sp in splits}

    def sane(self, result: Any) -> str | None:
        return _summary_sane(result["summary"]) or non_finite(result["data"], "data")


def _scene_data(scene_id: str, root: Path) -> dict[str, Any]:
    from predictors.data import catalog

    scene = catalog.load_scene(scene_id, root)
    tracks = [(t.agent_id, t.label, t.frames, t.positions) for t in scene.tracks]
    return {"tracks": tracks, "mpp": scene.meters_per_pixel, "size": scene.image_size}


def _sdd_root(data_root: Path, root: Path) -> None:
    _copy(data_root / "sdd" / "estimated_scales.yaml", root / "sdd" / "estimated_scales.yaml")
    for name in ("annotations.txt", "reference.jpg"):
        _copy(data_root / "sdd" / SDD_VIDEO / name, root / "sdd" / SDD_VIDEO / name)


ANNOTATION_SPEC = FieldSpec(
    sep=b" ",
    columns=(
        ("track_id", "id"),
        ("xmin", "int"),
        ("ymin", "int"),
        ("xmax", "int"),
        ("ymax", "int"),
        ("frame", "id"),
        ("lost", "flag"),
        ("occluded", "flag"),
        ("generated", "flag"),
        ("label", "label"),
    ),
    allowed=('"Pedestrian"', '"Biker"', '"Skater"', '"Cart"', '"Car"', '"Bus"'),
)


class Annotations(_SummaryKind):
    name = "annotations"

    def build(self) -> Path:
        _sdd_root(self.data_root, self.root)
        return self.root / "sdd" / SDD_VIDEO / "annotations.txt"

    def makers(self) -> tuple[Maker, ...]:
        return (*super().makers(), *(field_damage(ANNOTATION_SPEC),) * 8)


class Scales(_SummaryKind):
    name = "scales"

    def build(self) -> Path:
        _sdd_root(self.data_root, self.root)
        return self.root / "sdd" / "estimated_scales.yaml"

    def makers(self) -> tuple[Maker, ...]:
        return (*super().makers(), *(yaml_value,) * 6, yaml_scale_text, yaml_scale_text, yaml_tag)


def yaml_value(data: bytes, rng: random.Random) -> Damage:
    """One node of the scales YAML replaced, deleted, renamed or added (then dumped again)."""
    import yaml

    doc = yaml.safe_load(data)
    new, what = mutate_tree(doc, rng)
    must = _scales_invalid(new)
    return Damage(yaml.safe_dump(new, sort_keys=False).encode("utf-8"), f"YAML {what}", must_refuse=must)


def _scales_invalid(doc: Any) -> bool:
    """Whether a scales document breaks the format (`predictors.data.sdd.SCALES_FORMAT`) anywhere."""
    if not isinstance(doc, dict) or not doc:
        return True
    for videos in doc.values():
        if not isinstance(videos, dict):
            return True
        for video, entry in videos.items():
            if not (isinstance(video, str) and re.fullmatch(r"video\d+", video)):
                return True
            if not isinstance(entry, dict) or "scale" not in entry:
                return True
            scale = entry["scale"]
            if (
                isinstance(scale, bool)
                or not isinstance(scale, int | float)
                or not (math.isfinite(scale) and scale > 0)
            ):
                return True
    return False


def yaml_scale_text(data: bytes, rng: random.Random) -> Damage:
    """One ``scale:`` value of the YAML text replaced by a `FIELD_VALUES` value (YAML reads it)."""
    import yaml

    lines = _lines(data)
    idx = [i for i, line in enumerate(lines) if line.strip().startswith(b"scale:")]
    i = rng.choice(idx)
    value = rng.choice(FIELD_VALUES)
    head = lines[i].split(b":")[0]
    lines[i] = head + b": " + value.encode("utf-8")
    new = b"\n".join(lines)
    try:
        must = _scales_invalid(yaml.safe_load(new))
    except yaml.YAMLError:
        must = True
    return Damage(new, f"line {i + 1} scale: {value!r}", must_refuse=must)


def yaml_tag(data: bytes, rng: random.Random) -> Damage:
    tag = rng.choice(
        (b"!!python/object/apply:os.system ['true']", b"!!binary AAAA", b"*undefined_alias", b"&a [*a]")
    )
    lines = _lines(data)
    idx = [i for i, line in enumerate(lines) if line.strip().startswith(b"scale:")]
    i = rng.choice(idx)
    lines[i] = lines[i].split(b":")[0] + b": " + tag
    return Damage(b"\n".join(lines), f"line {i + 1} scale: {tag!r}", must_refuse=True)


LONG_CSV_SPEC = FieldSpec(
    sep=b",",
    columns=(
        ("trackId", "int"),
        ("frame", "int"),
        ("x", "float"),
        ("y", "float"),
        ("sceneId", "name"),
        ("metaId", "int"),
    ),
    skip_lines=1,
)


class LongCsv(_SummaryKind):
    name = "longterm_csv"
    dataset = "sdd-processed"

    def build(self) -> Path:
        _copy(self.data_root / SHORT_DIR / "H_SDD.txt", self.root / SHORT_DIR / "H_SDD.txt")
        lines = (self.data_root / LONG_CSV).read_bytes().splitlines(keepends=True)
        path = self.root / LONG_CSV
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"".join(lines[: 1 + 35 * LONG_CSV_WINDOWS]))
        return path

    def makers(self) -> tuple[Maker, ...]:
        scenes = sorted({line.split(b",")[4].decode() for line in _lines(self.original)[1:] if line.strip()})
        spec = dataclasses.replace(LONG_CSV_SPEC, allowed=tuple(scenes))
        return (*super().makers(), *(field_damage(spec),) * 8)


TRAJNET_SPEC = FieldSpec(sep=None, columns=(("frame", "int"), ("id", "int"), ("x", "float"), ("y", "float")))


class TrajnetTxt(_SummaryKind):
    name = "trajnet_txt"
    dataset = "sdd-processed"

    def build(self) -> Path:
        _copy(self.data_root / SHORT_DIR / "H_SDD.txt", self.root / SHORT_DIR / "H_SDD.txt")
        return _copy(
            self.data_root / SHORT_DIR / "test" / TRAJNET_FILE, self.root / SHORT_DIR / "test" / TRAJNET_FILE
        )

    def makers(self) -> tuple[Maker, ...]:
        return (*super().makers(), *(field_damage(TRAJNET_SPEC),) * 8)


def _h_sdd_version_a(fields: list[bytes]) -> bool:
    return len(fields) > 3 and fields[3].strip() == b"A" and fields[0].startswith(b"hyang_8")


H_SDD_SPEC = FieldSpec(
    sep=b"\t",
    columns=(*((f"col{i}", "float") for i in range(12)), ("Ratio", "positive")),
    skip_lines=1,
    line_filter=_h_sdd_version_a,
)


class HSdd(TrajnetTxt):
    """H_SDD.txt: the metres-per-pixel table behind the processed splits."""

    name = "h_sdd"

    def build(self) -> Path:
        super().build()
        return self.root / SHORT_DIR / "H_SDD.txt"

    def makers(self) -> tuple[Maker, ...]:
        return (*_SummaryKind.makers(self), *(h_sdd_ratio,) * 6)


def h_sdd_ratio(data: bytes, rng: random.Random) -> Damage:
    """The Ratio of one row replaced (refusal is due where the row is the hyang_8 version-A one)."""
    lines = _lines(data)
    i = rng.choice([i for i in range(1, len(lines)) if lines[i].strip()])
    if rng.random() < 0.5:  # aim at the row the split reads
        i = next(i for i in range(1, len(lines)) if _h_sdd_version_a(lines[i].split(b"\t")))
    fields = lines[i].rstrip(b"\r").split(b"\t")
    value = rng.choice(FIELD_VALUES)
    must = _h_sdd_version_a(fields) and field_must_refuse("positive", value)
    fields[-1] = value.encode("utf-8")
    lines[i] = b"\t".join(fields) + (b"\r" if lines[i].endswith(b"\r") else b"")
    return Damage(b"\n".join(lines), f"line {i + 1} Ratio = {value!r}", must_refuse=must)


ETH_SPEC = FieldSpec(sep=b"\t", columns=(("frame", "int"), ("ped_id", "int"), ("x", "float"), ("y", "float")))


class EthUcy(FileKind):
    """An ETH/UCY Social-GAN text file, read by `catalog.load_scene` (``dilong data summary --dataset
    eth-ucy`` refuses even the undamaged data: see tests/test_fuzz_files.py)."""

    name = "eth_ucy"
    needs_data = True
    entry = "predictors.data.catalog.load_scene('eth-ucy:...')"

    def build(self) -> Path:
        rel = Path("eth_ucy") / "sgan_format_socialimplicit" / "all_data" / ETH_FILE
        return _copy(self.data_root / rel, self.root / rel)

    def call(self) -> tuple[str, Any]:
        return self.library(lambda: _scene_data(f"eth-ucy:{Path(ETH_FILE).stem}", self.root))

    def makers(self) -> tuple[Maker, ...]:
        return (*super().makers(), *(field_damage(ETH_SPEC),) * 8)


class Mask(FileKind):
    """A Y-Net semantic mask PNG, read as the env and Di-Long read it (`catalog.scene_semantic_map`)."""

    name = "mask"
    text = False
    needs_data = True
    entry = "predictors.data.catalog.scene_semantic_map"

    def build(self) -> Path:
        _sdd_root(self.data_root, self.root)
        key = SDD_VIDEO.replace("/video", "_")
        rel = Path("sdd_semantic") / "train_masks" / f"{key}_mask.png"
        return _copy(self.data_root / rel, self.root / rel)

    def call(self) -> tuple[str, Any]:
        from predictors.data import catalog

        with quiet_fd2():
            return self.library(lambda: catalog.scene_semantic_map(f"sdd:{SDD_VIDEO}", self.root))

    def makers(self) -> tuple[Maker, ...]:
        return (*BYTE_DAMAGE, png_chunk_edit, png_chunk_edit, *(png_reencode,) * 4)

    def sane(self, result: Any) -> str | None:
        labels, _ = result
        if labels.dtype != np.uint8 or labels.ndim != 2 or (labels.size and labels.max() > 5):
            return f"labels of dtype {labels.dtype}, shape {labels.shape}, max {labels.max()}"
        return None


def png_chunk_edit(data: bytes, rng: random.Random) -> Damage:
    """One bit of one chunk's payload flipped, the CRC made to match (only zlib's checksum is left)."""
    chunks = png_chunks(data)
    i = rng.randrange(len(chunks))
    payload = bytearray(chunks[i][2])
    if not payload:
        return Damage(data, "no-op (empty chunk)")
    pos, bit = rng.randrange(len(payload)), rng.randrange(8)
    payload[pos] ^= 1 << bit
    return Damage(
        png_with_chunk(data, i, bytes(payload)),
        f"chunk {chunks[i][1].decode()} byte {pos} bit {bit}, CRC fixed",
    )


def png_reencode(data: bytes, rng: random.Random) -> Damage:
    """The label map re-encoded wrongly: out-of-range labels, 16 bit, colour, alpha, another size, JPEG."""
    import cv2

    labels = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    how = rng.choice(("label", "16bit", "bgr", "bgra", "size", "jpeg", "same"))
    if how == "label":
        out = labels.copy()
        y, x = rng.randrange(out.shape[0]), rng.randrange(out.shape[1])
        value = rng.choice((6, 7, 128, 255))
        out[y, x] = value
        return Damage(
            cv2.imencode(".png", out)[1].tobytes(), f"label {value} at ({x}, {y})", must_refuse=True
        )
    if how == "16bit":
        return Damage(
            cv2.imencode(".png", labels.astype(np.uint16))[1].tobytes(), "16-bit PNG", must_refuse=True
        )
    if how in ("bgr", "bgra"):
        code = cv2.COLOR_GRAY2BGR if how == "bgr" else cv2.COLOR_GRAY2BGRA
        img = cv2.cvtColor(labels, code)
        return Damage(cv2.imencode(".png", img)[1].tobytes(), f"{how} PNG", must_refuse=True)
    if how == "size":
        small = cv2.resize(labels, (labels.shape[1] // 2, labels.shape[0]), interpolation=cv2.INTER_NEAREST)
        return Damage(cv2.imencode(".png", small)[1].tobytes(), "half-width PNG", must_refuse=True)
    if how == "jpeg":
        return Damage(cv2.imencode(".jpg", labels)[1].tobytes(), "a grey JPEG named .png")
    return Damage(
        cv2.imencode(".png", labels, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes(), "re-compressed PNG"
    )


# --------------------------------------------------------------------------- checksummed artefacts
class Manifest(FileKind):
    """An episode manifest written by `write_manifest`, read by `read_manifest` and checked against
    the env (`validate_manifest`), as ``dilong agent eval --episodes`` does."""

    name = "manifest"
    checksummed = True
    entry = "dilong_env.episodes.read_manifest + validate_manifest"
    _env = None

    def build(self) -> Path:
        from dilong_env.episodes import write_manifest

        env = self.env()
        env.reset(seed=0)
        episodes = env.draw_episodes(3, np.random.default_rng(0))
        (self.root / "other.json").write_text('{"untouched": true}\n')
        return write_manifest(
            self.root / "episodes.json", episodes, meta={"scene": "synthetic:plaza", "n": 3}
        )

    @classmethod
    def env(cls):
        if cls._env is None:
            from dilong_env.env import DiLongCrowdEnv

            cls._env = DiLongCrowdEnv(
                config={
                    "predictor": "none",
                    "observation": {"type": "kinematics"},
                    "forecast": {"cache": False},
                }
            )
        return cls._env

    def call(self) -> tuple[str, Any]:
        from dilong_env.episodes import read_manifest, validate_manifest

        def load():
            episodes = read_manifest(self.target)
            return validate_manifest(episodes, self.env(), where=self.target)

        return self.library(load)

    def makers(self) -> tuple[Maker, ...]:
        return (*super().makers(), *(manifest_edit,) * 6, manifest_unsigned_number)


def manifest_edit(data: bytes, rng: random.Random) -> Damage:
    """One JSON node changed; the checksum left stale (must be refused), re-signed or removed (an edit)."""
    from predictors.integrity import sign_json

    doc = json.loads(data)
    new, what = mutate_tree(doc, rng)
    how = rng.choice(("stale", "stale", "re-signed", "unsigned"))
    if how == "re-signed" and isinstance(new, dict):
        new = sign_json(new)
    elif how == "unsigned" and isinstance(new, dict):
        new.pop("sha256", None)
    return Damage(json_bytes(new), f"{what} ({how} checksum)", edit=how != "stale")


def manifest_unsigned_number(data: bytes, rng: random.Random) -> Damage:
    """The checksum's key damaged *and* a number changed: damage, not a hand-written manifest."""
    doc = json.loads(data)
    doc["sha25" + rng.choice("47x")] = doc.pop("sha256")
    episode = doc["episodes"][rng.randrange(len(doc["episodes"]))]
    key = rng.choice(("start_time", "time_limit"))
    episode[key] = episode[key] + rng.choice((-0.5, 0.25, 1.0))
    return Damage(json_bytes(doc), f"checksum key renamed and an episode's {key} changed", must_refuse=True)


class WindowCache(FileKind):
    """A window cache entry (`predictors.data.cache`): damaged entries are rebuilt, never used or refused."""

    name = "window_cache"
    checksummed = True
    may_refuse = False
    text = False
    entry = "predictors.data.catalog.load_scene_windows (through ArrayCache)"

    def build(self) -> Path:
        from predictors.data import catalog
        from predictors.data.cache import ArrayCache
        from predictors.data.windows import WindowConfig

        self.cache = ArrayCache(self.root)
        self.cache.save("other", "0" * 32, {"a": np.arange(5.0)}, {"untouched": True})
        catalog.load_scene_windows("synthetic:plaza", WindowConfig.preset("long"), None, self.cache)
        (entry,) = self.root.glob("scene-windows-*.npz")
        return entry

    def call(self) -> tuple[str, Any]:
        from predictors.data import catalog
        from predictors.data.windows import WindowConfig

        logger = logging.getLogger("predictors.data.cache")
        level = logger.level
        logger.setLevel(logging.ERROR)  # "rebuilding cache entry" is the expected warning
        try:
            w = catalog.load_scene_windows("synthetic:plaza", WindowConfig.preset("long"), None, self.cache)
        finally:
            logger.setLevel(level)
        return "ok", w.to_arrays()

    def makers(self) -> tuple[Maker, ...]:
        return (*BYTE_DAMAGE, cache_header, cache_header)


def cache_header(data: bytes, rng: random.Random) -> Damage:
    """The entry rewritten as a valid zip whose header is wrong (version, key, digests, metadata)."""
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    header = json.loads(bytes(arrays["__header__"]).decode())
    new, what = mutate_tree(header, rng, skip=lambda p: len(p) > 2)
    raw = rng.choice(
        (json.dumps(new).encode(), json.dumps(new).encode()[:-3], json.dumps(new).encode("utf-16"))
    )
    arrays["__header__"] = np.frombuffer(raw, np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return Damage(buf.getvalue(), f"header {what}")


class Checkpoint(FileKind):
    """A Di-Long checkpoint (the shipped one, copied), loaded as the env and ``predict eval`` load it."""

    name = "checkpoint"
    checksummed = True
    text = False
    entry = "predictors.dilong.serving.DiLongPredictor"

    def build(self) -> Path:
        from predictors.dilong.serving import DEFAULT_CHECKPOINT

        (self.root / "config.json").write_text('{"untouched": true}\n')
        return _copy(DEFAULT_CHECKPOINT, self.root / "best.pt")

    def call(self) -> tuple[str, Any]:
        from predictors.dilong.serving import DiLongPredictor
        from predictors.dilong.training import load_checkpoint

        def load():
            payload = load_checkpoint(self.target)
            predictor = DiLongPredictor(self.target)
            return {"payload": payload, "predictor": (predictor.fps, predictor.obs_len, predictor.pred_len)}

        return self.library(load)

    def makers(self) -> tuple[Maker, ...]:
        return (*BYTE_DAMAGE, checkpoint_resigned, checkpoint_field, checkpoint_field, checkpoint_field)

    def sane(self, result: Any) -> str | None:
        from predictors.dilong.serving import DiLongPredictor
        from predictors.protocol import PredictionRequest

        predictor = DiLongPredictor(self.target)
        history = np.cumsum(np.full((3, predictor.obs_len, 2), 1.0), axis=1)
        out = predictor.predict(PredictionRequest(history), 2, np.random.default_rng(0)).samples
        if out.shape != (3, 2, predictor.pred_len, 2) or not np.isfinite(out).all():
            return f"a forecast of shape {out.shape}, finite: {bool(np.isfinite(out).all())}"
        return None


def checkpoint_resigned(data: bytes, rng: random.Random) -> Damage:
    """A byte of the torch zip changed and the file checksum recomputed (its payload checksums are not)."""
    from predictors.dilong import training

    body = bytearray(data[: -training._FILE_TRAILER])
    body[-2:] = b"\x00\x00"  # the zip comment's length, as torch.save wrote it
    pos = rng.randrange(len(body) - 22)
    body[pos] ^= 1 << rng.randrange(8)
    return Damage(training._sign_zip(bytes(body)), f"byte {pos} changed, file checksum re-signed", edit=True)


def checkpoint_field(data: bytes, rng: random.Random) -> Damage:
    """A metadata value of the payload replaced, saved with valid checksums (as another version might)."""
    import torch

    from predictors.dilong.training import save_checkpoint

    payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
    payload.pop("checksums", None)
    meta = {k: v for k, v in payload.items() if k not in ("model", "optimizer", "history")}
    new, what = mutate_tree(meta, rng, skip=lambda p: p[0] == "train_config" and len(p) > 1)
    payload = {
        **new,
        "model": payload["model"],
        "optimizer": payload["optimizer"],
        "history": payload["history"],
    }
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "edited.pt"
        save_checkpoint(path, payload)
        return Damage(path.read_bytes(), f"payload {what}, re-saved with checksums", edit=True)


class _PolicyKind(FileKind):
    """A tiny SB3 run folder from `agents.train.train`, loaded by `agents.policies.resolve_policy`."""

    checksummed = True
    entry = "agents.policies.resolve_policy (dilong agent eval --policy RUN)"
    file = "model.zip"
    _run: Path | None = None

    @classmethod
    def trained_run(cls, base: Path) -> Path:
        """One tiny PPO run with normalised observations, shared by the policy kinds."""
        if _PolicyKind._run is None or not _PolicyKind._run.is_dir():
            from agents.train import train
            from agents.train_config import TrainConfig

            config = TrainConfig(
                algo="ppo",
                forecast="none",
                n_eval_episodes=1,
                eval_freq=0,
                checkpoint_freq=0,
                total_steps=32,
                n_steps=32,
                batch_size=16,
                n_epochs=1,
                features_dim=8,
                robot_dim=4,
                agent_dim=4,
                forecast_dim=4,
                obstacle_dim=4,
                net_arch=[8],
                normalize_obs_keys=["robot"],
                env_config={"forecast": {"cache": False}, "episode": {"max_time": 12.0}},
                out=str(base / "policy-run"),
            )
            logging.getLogger("agents.train").setLevel(logging.ERROR)  # no tensorboard: a warning
            _PolicyKind._run = train(config, progress=False)
        return _PolicyKind._run

    #: False: model.zip's .sha256 sidecar is removed, as for a model trained elsewhere (the
    #: statistics keep theirs: unsigned ones are refused, so they have no kind of their own)
    signed = True

    def build(self) -> Path:
        run = self.trained_run(self.root.parent)
        shutil.copytree(run, self.root, dirs_exist_ok=True)
        if not self.signed:
            (self.root / "model.zip.sha256").unlink()
        return self.root / self.file

    def call(self) -> tuple[str, Any]:
        from agents.policies import resolve_policy

        def load():
            policy = resolve_policy(str(self.root))
            obs = {
                k: np.full(space.shape, 0.25, np.float32)
                for k, space in policy.model.observation_space.items()
            }
            norm = policy.normalization
            return {
                "name": policy.name,
                "params": policy.model.policy.state_dict(),
                "residual": None if policy.residual is None else vars(policy.residual),
                "normalization": None
                if norm is None
                else {k: (v.mean, v.var) for k, v in norm.obs_rms.items()},
                "action": policy.act(obs),
            }

        return self.library(load)

    def sane(self, result: Any) -> str | None:
        return non_finite(result["action"]) or non_finite(result["normalization"])


class PolicyModel(_PolicyKind):
    name = "policy_model"
    text = False


class PolicyStats(_PolicyKind):
    name = "policy_stats"
    text = False
    file = "vecnormalize.pkl"


class PolicySidecar(_PolicyKind):
    """model.zip's checksum file (``sha256sum`` format) itself damaged."""

    name = "policy_sidecar"
    file = "model.zip.sha256"

    def names(self) -> tuple[str, ...]:
        return (self.target.name, "model.zip")


class PolicyModelUnsigned(PolicyModel):
    """A model.zip without its sidecar (a run trained before sidecars): only the zip's CRC-32s guard it."""

    name = "policy_model_unsigned"
    signed = False


class PolicyConfig(_PolicyKind):
    """The run's train_config.json: no checksum, so a still-valid edited value may load (as raw data)."""

    name = "policy_config"
    checksummed = False
    file = "train_config.json"

    def makers(self) -> tuple[Maker, ...]:
        return (*super().makers(), *(plain_json_edit,) * 6)

    def sane(self, result: Any) -> str | None:
        baseline = self.baseline_params
        if fingerprint(result["params"]) != baseline:
            return "the model's weights changed, though only train_config.json was edited"
        return super().sane(result)

    def prepare(self) -> None:
        super().prepare()
        _, result = self.call()
        self.baseline_params = fingerprint(result["params"])


def plain_json_edit(data: bytes, rng: random.Random) -> Damage:
    new, what = mutate_tree(json.loads(data), rng)
    return Damage(json_bytes(new), f"JSON {what}", edit=True)


#: Every file kind, in report order.
KINDS: dict[str, type[FileKind]] = {
    k.name: k
    for k in (
        Annotations,
        Scales,
        LongCsv,
        TrajnetTxt,
        HSdd,
        EthUcy,
        Mask,
        Manifest,
        WindowCache,
        Checkpoint,
        PolicyModel,
        PolicyStats,
        PolicySidecar,
        PolicyConfig,
        PolicyModelUnsigned,
    )
}


def run_kind(kind: FileKind, trials: int, seed: int = 0, first: int = 0) -> Tally:
    """``trials`` damaged files of one prepared kind; trial i draws from ``Random(f"{seed}:{name}:{i}")``."""
    tally = Tally()
    for i in range(first, first + trials):
        rng = random.Random(f"{seed}:{kind.name}:{i}")
        status, detail = run_trial(kind, rng)
        tally.add(status, f"[seed {seed} trial {i}] {detail}")
    return tally


# =========================================================================== env
#: The config grid the env half draws from.
ENV_GRID: dict[str, tuple[Any, ...]] = {
    "mode": ("replay", "reactive"),
    "predictor": ("none", "cv", "cv-sampled", "linear", "oracle"),
    "action": ("holonomic", "unicycle"),
    "observation": ("forecast", "kinematics"),
    "frame": ("world", "robot", "goal"),
    "guidance": ("direct", "path"),
    "setting": ("long", "short"),
    "protocol": ("replace", "random"),
}


def env_config(choice: dict[str, Any], sizes: dict[str, Any] | None = None) -> dict[str, Any]:
    """An env config from one point of `ENV_GRID` (and small sizes): short episodes, no disk cache."""
    sizes = {
        "n_agents": 4,
        "samples": 2,
        "horizon": 5,
        "forecast_samples": 3,
        "n_rays": 8,
        "max_time": 6.0,
        **(sizes or {}),
    }
    horizon = min(sizes["horizon"], 30 if choice.get("setting", "long") == "long" else 12)
    config = {
        "scene": choice.get("scene", "synthetic:plaza"),
        "mode": choice["mode"],
        "predictor": choice["predictor"],
        "action": {"type": choice["action"], "allow_reverse": bool(sizes.get("allow_reverse", False))},
        "observation": {
            "type": choice["observation"],
            "frame": choice["frame"],
            "n_agents": sizes["n_agents"],
            "samples": sizes["samples"],
            "horizon_steps": horizon,
            "n_rays": sizes["n_rays"],
        },
        "guidance": {"type": choice["guidance"]},
        "forecast": {
            "setting": choice.get("setting", "long"),
            "cache": False,
            "samples": max(sizes["samples"], sizes["forecast_samples"]),
            "interval": sizes.get("interval", 1.0),
        },
        "episode": {
            "max_time": sizes["max_time"],
            "protocol": choice.get("protocol", "replace"),
            "terminate_on_collision": bool(sizes.get("terminate_on_collision", True)),
        },
    }
    if choice.get("data_root"):
        config["data_root"] = str(choice["data_root"])
    if choice.get("protocol", "replace") == "replace":
        # the replace protocol needs tracks that fit the time limit: the plaza's and hyang/video8's do at 20 s
        config["episode"]["max_time"] = max(sizes["max_time"], 20.0)
    return config


def random_env_choice(rng: random.Random, data_root: Path | None = None) -> tuple[dict, dict]:
    choice = {k: rng.choice(v) for k, v in ENV_GRID.items()}
    scenes = ["synthetic:plaza"] * 3
    if data_root is not None:
        scenes += ["sdd:hyang/video8", "sdd:hyang/video9"]
    choice["scene"] = rng.choice(scenes)
    if choice["scene"] == "sdd:hyang/video9":
        choice["protocol"] = "random"  # no track of hyang/video9 qualifies for the replace protocol
    if choice["scene"].startswith("sdd:"):
        choice["data_root"] = data_root
    sizes = {
        "n_agents": rng.randint(1, 10),
        "samples": rng.randint(1, 4),
        "horizon": rng.randint(1, 30),
        "forecast_samples": rng.randint(1, 6),
        "n_rays": rng.choice((0, 1, 8, 32)),
        "max_time": rng.choice((3.0, 6.0, 12.0)),
        "allow_reverse": rng.random() < 0.5,
        "terminate_on_collision": rng.random() < 0.7,
        "interval": rng.choice((0.5, 1.0, 2.0)),
    }
    return choice, sizes


#: Actions that are valid (and must be taken) though odd: extreme values are clipped to [-1, 1].
ODD_ACTIONS: tuple[Any, ...] = (
    np.array([1e30, -1e30]),
    np.array([1e308, 1e-308]),
    np.array([-1.0, 1.0], np.float16),
    np.array([3, -4], np.int64),
    np.array([255, 0], np.uint8),
    [0.5, -0.5],
    (1, 1),
    np.zeros(2, np.float32),
    np.array([np.finfo(np.float32).max, np.finfo(np.float32).tiny], np.float32),
    np.array([-0.0, 0.0]),
)
#: Actions every env must refuse with a ValueError.
BAD_ACTIONS: tuple[Any, ...] = (
    np.array([np.nan, 0.0]),
    np.array([0.0, np.inf]),
    np.array([-np.inf, np.nan], np.float32),
    np.array([np.inf, 0.0], np.float16),
    np.zeros(3),
    np.zeros(1),
    np.zeros((2, 1)),
    np.zeros((1, 2)),
    np.float64(0.5),
    np.array([1 + 2j, 0]),
    np.array(["a", "b"]),
    np.array([True, False]),
    [True, 0.5],
    None,
    "go",
    {"x": 1},
    [[0.1], [0.2, 0.3]],
    np.array([object(), 1], dtype=object),
)


def action_is_valid(action: Any) -> bool:
    """The env's documented contract: a real numeric array of shape (2,), finite."""
    try:
        arr = np.asarray(action)
    except (TypeError, ValueError):
        return False
    if arr.dtype.kind not in "iuf" or arr.shape != (2,):
        return False
    return bool(np.isfinite(arr.astype(np.float64)).all())


def observation_problem(env: Any, obs: Any) -> str | None:
    """Why an observation breaks the env's contract (None: in the space, float32, finite)."""
    space = env.observation_space
    if not isinstance(obs, dict) or set(obs) != set(space.spaces):
        keys = sorted(obs) if isinstance(obs, dict) else type(obs).__name__
        return f"observation keys {keys} != {sorted(space.spaces)}"
    for key, box in space.spaces.items():
        value = obs[key]
        if not isinstance(value, np.ndarray) or value.dtype != np.float32 or value.shape != box.shape:
            what = f"{type(value).__name__} {getattr(value, 'dtype', '')} {getattr(value, 'shape', '')}"
            return f"obs[{key!r}] is {what}"
        if not np.isfinite(value).all():
            return f"obs[{key!r}] has non-finite values"
        if not box.contains(value):
            low = np.flatnonzero((value < box.low) | (value > box.high))
            return f"obs[{key!r}] leaves its box at {low[:3].tolist()}: {value[low[:3]].tolist()}"
    return None


def step_problem(env: Any, out: tuple) -> str | None:
    obs, reward, terminated, truncated, info = out
    problem = observation_problem(env, obs)
    if problem:
        return problem
    if not isinstance(reward, float) or not math.isfinite(reward):
        return f"reward {reward!r}"
    if not isinstance(terminated, bool) or not isinstance(truncated, bool):
        return f"terminated {terminated!r}, truncated {truncated!r}"
    return non_finite(info, "info")


def rollout(
    env: Any, seed: int, actions: list[Any], max_steps: int | None = None
) -> tuple[list[str], str | None]:
    """Reset with ``seed`` and take ``actions`` (bad ones must be refused and change nothing).

    Returns (fingerprint of each accepted step, the first contract breach or None).
    """
    obs, info = env.reset(seed=seed)
    problem = observation_problem(env, obs) or non_finite(info, "reset info")
    if problem:
        return [], f"reset: {problem}"
    prints = [fingerprint((obs, info))]
    for i, action in enumerate(actions):
        if max_steps is not None and len(prints) > max_steps:
            break
        valid = action_is_valid(action)
        try:
            out = env.step(action)
        except ValueError as exc:
            if valid:
                return prints, f"step {i}: valid action {action!r} refused: {exc}"
            if "\n" in str(exc) or "action" not in str(exc):
                return prints, f"step {i}: refusal of {action!r} is not one sentence about the action: {exc}"
            continue
        except Exception as exc:
            return prints, f"step {i}: action {_short(action)} -> {_traceback_tail(exc)}"
        if not valid:
            return prints, f"step {i}: invalid action {_short(action)} was taken"
        problem = step_problem(env, out)
        if problem:
            return prints, f"step {i} (action {_short(action)}): {problem}"
        prints.append(fingerprint(out))
        if out[2] or out[3]:
            try:
                env.step(np.zeros(2))
            except RuntimeError:
                pass
            else:
                return prints, "a step after the episode's end was taken"
            break
    return prints, None


def _short(value: Any) -> str:
    text = repr(value).replace("\n", " ")
    return text if len(text) <= 80 else text[:77] + "..."


def random_actions(rng: random.Random, n: int, bad_rate: float = 0.1) -> list[Any]:
    out: list[Any] = []
    for _ in range(n):
        r = rng.random()
        if r < bad_rate:
            out.append(rng.choice(BAD_ACTIONS))
        elif r < bad_rate + 0.1:
            out.append(rng.choice(ODD_ACTIONS))
        else:
            out.append(np.array([rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2)], np.float32))
    return out


def fuzz_env(steps: int, seed: int = 0, data_root: Path | None = None, determinism_every: int = 4) -> Tally:
    """Random configs and actions until ``steps`` env steps were taken; every ``determinism_every``-th
    episode is replayed in a fresh env (the same seed and actions must give the same steps)."""
    from dilong_env.env import DiLongCrowdEnv

    tally = Tally()
    episode = 0
    while tally.steps < steps:
        rng = random.Random(f"{seed}:env:{episode}")
        choice, sizes = random_env_choice(rng, data_root)
        config = env_config(choice, sizes)
        label = f"[seed {seed} episode {episode}] {choice['scene']} {json.dumps(config, sort_keys=True)}"
        actions = random_actions(rng, int(sizes["max_time"] * 5) + 5)
        env_seed = rng.randrange(2**31)
        extra = 0
        try:
            env = DiLongCrowdEnv(config=config)
            prints, problem = rollout(env, env_seed, actions)
            if problem is None and episode % determinism_every == 0:
                # refused actions must have changed nothing: the valid ones alone give the same episode
                clean = [a for a in actions if action_is_valid(a)]
                again, problem = rollout(DiLongCrowdEnv(config=config), env_seed, clean)
                extra += max(0, len(again) - 1)
                if problem is None and again != prints:
                    first = next(i for i, (a, b) in enumerate(zip(prints, again, strict=False)) if a != b)
                    problem = f"the same seed and valid actions gave another step {first} in a fresh env"
                if problem is None:
                    repeat, problem = rollout(env, env_seed, actions)  # the same env, after an episode
                    extra += max(0, len(repeat) - 1)
                    if problem is None and repeat != prints:
                        problem = "the same seed and actions gave another episode in the same env"
        except Exception as exc:
            prints, problem = [], f"env -> {_traceback_tail(exc)}"
        tally.steps += max(0, len(prints) - 1) + extra
        tally.add("FAILED" if problem else "identical", f"{label}: {problem}")
        episode += 1
    return tally


# =========================================================================== the benchmark
def run(
    profile: str,
    data_root: Path | None,
    seed: int,
    out: Path | None,
    kinds: list[str] | None = None,
) -> dict[str, Any]:
    """Run a profile; returns (and writes) the record. Files spread evenly over the kinds that can run."""
    from predictors.atomic import atomic_write_json

    sizes = PROFILES[profile]
    logging.getLogger().addHandler(logging.NullHandler())  # main()'s basicConfig must not grab a StringIO
    logging.getLogger().setLevel(logging.ERROR)
    names = kinds or list(KINDS)
    runnable = [n for n in names if data_root is not None or not KINDS[n].needs_data]
    skipped = [n for n in names if n not in runnable]
    start = time.perf_counter()
    record: dict[str, Any] = {
        "benchmark": "fuzz",
        "profile": profile,
        "seed": seed,
        "data_root": str(data_root) if data_root else None,
        "kinds": {},
    }
    print(f"fuzz profile {profile}, seed {seed}, data root {data_root or 'none'}")
    print("'different': raw data only, another still sane result; FAILED: a traceback, a bad message, a "
          "silently different number or another file changed")  # fmt: skip
    t0 = time.perf_counter()
    env = fuzz_env(sizes["env_steps"], seed, data_root)
    record["env"] = {**env.to_dict(), "episodes": env.tried, "seconds": round(time.perf_counter() - t0, 1)}
    _print_row("env (episodes)", env, time.perf_counter() - t0, extra=f"{env.steps} steps")
    for line in env.failures[:3]:
        print(f"    FAILED {line[:300]}")
    per_kind = math.ceil(sizes["files"] / max(1, len(runnable)))
    total = Tally()
    saved_cache = os.environ.get("DILONG_CACHE_DIR")
    with tempfile.TemporaryDirectory(prefix="dilong-fuzz-") as tmp:
        os.environ["DILONG_CACHE_DIR"] = str(Path(tmp) / "cache")  # never the user's cache
        for name in runnable:
            t0 = time.perf_counter()
            kind = KINDS[name](Path(tmp), data_root)
            kind.prepare()
            tally = run_kind(kind, per_kind, seed)
            total.merge(tally)
            seconds = time.perf_counter() - t0
            record["kinds"][name] = {**tally.to_dict(), "entry": kind.entry, "seconds": round(seconds, 1)}
            _print_row(name, tally, seconds)
            for line in tally.failures[:3]:
                print(f"    FAILED {line[:300]}")
    if saved_cache is None:
        os.environ.pop("DILONG_CACHE_DIR", None)
    else:
        os.environ["DILONG_CACHE_DIR"] = saved_cache
    record["files"] = total.to_dict()
    record["skipped_kinds"] = skipped
    record["seconds"] = round(time.perf_counter() - start, 1)
    _print_row("files (all kinds)", total, sum(k["seconds"] for k in record["kinds"].values()))
    if skipped:
        print(f"skipped (no data root): {', '.join(skipped)}")
    if out is not None:
        atomic_write_json(out, record)
        print(f"wrote {out}")
    return record


def _print_row(name: str, t: Tally, seconds: float, extra: str = "") -> None:
    print(
        f"{name:<18} tried {t.tried:>6}  refused {t.refused:>6}  identical {t.identical:>6}  "
        f"different {t.different:>5}  FAILED {t.failed:>4}  {seconds:6.1f} s {extra}",
        flush=True,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.fuzz", description=__doc__.splitlines()[0])
    parser.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    parser.add_argument(
        "--data-root", default=None, help="default: $DILONG_DATA_ROOT (real-data kinds need it)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kinds", nargs="+", choices=list(KINDS), default=None, help="default: all")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/fuzz.json"))
    args = parser.parse_args(argv)
    root = args.data_root or os.environ.get("DILONG_DATA_ROOT")
    data_root = Path(root) if root and Path(root).is_dir() else None
    record = run(args.profile, data_root, args.seed, args.out, args.kinds)
    return 1 if record["env"]["failed"] or record["files"]["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
