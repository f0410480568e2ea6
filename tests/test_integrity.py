"""Checksums: a damaged artefact is refused with its name, an intact one loads unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from predictors.integrity import (
    ChecksumError,
    digest_arrays,
    sign_json,
    verify_json,
    verify_sidecar,
    write_sidecar,
)


def test_signed_json_round_trips_and_any_change_is_caught() -> None:
    doc = {"episodes": [{"start": [1.0, 2.0], "time_limit": 30.0}], "version": 1}
    signed = sign_json(doc)
    assert verify_json(json.loads(json.dumps(signed)), "m.json") == doc
    tampered = json.loads(json.dumps(signed))
    tampered["episodes"][0]["start"][0] = 1e6
    with pytest.raises(ChecksumError, match=r"m\.json is damaged or was edited"):
        verify_json(tampered, "m.json")
    with pytest.raises(ChecksumError, match="has no 'sha256' checksum"):
        verify_json(doc, "m.json")
    assert verify_json(doc, "m.json", required=False) == doc


def test_array_digest_sees_one_flipped_bit_and_ignores_order() -> None:
    weights = {"a": torch.arange(6, dtype=torch.float32).reshape(2, 3), "b": np.ones(4, np.int64)}
    digest = digest_arrays(weights)
    assert digest == digest_arrays(dict(reversed(list(weights.items()))))
    flipped = weights["a"].clone()
    flipped.view(torch.int32)[0, 1] ^= 1
    assert digest_arrays({**weights, "a": flipped}) != digest
    assert digest_arrays({**weights, "a": weights["a"].reshape(3, 2)}) != digest  # shape counts


def test_sidecar_catches_a_flipped_byte(tmp_path: Path) -> None:
    path = tmp_path / "model.zip"
    path.write_bytes(bytes(range(256)) * 10)
    write_sidecar(path)
    verify_sidecar(path)
    data = bytearray(path.read_bytes())
    data[1000] ^= 0x40
    path.write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match=r"model\.zip is damaged"):
        verify_sidecar(path)
    other = tmp_path / "other.zip"
    other.write_bytes(b"x")
    with pytest.raises(ChecksumError, match=r"no checksum file other\.zip\.sha256"):
        verify_sidecar(other)
    verify_sidecar(other, required=False)
