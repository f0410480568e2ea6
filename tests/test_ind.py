"""The inD reader against a synthetic dataset written in the official format."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
from ind_fixture import (
    RECORDING_META_HEADER,
    TRACKS_HEADER,
    TRACKS_META_HEADER,
    IndFixture,
    write_ind_fixture,
)

from predictors.data.errors import DataFormatError, DataNotFoundError
from predictors.data.ind import (
    IND_CLASS_MAP,
    IND_TEST_RECORDINGS,
    IND_TRAIN_RECORDINGS,
    ind_split,
    list_recordings,
    load_recording,
    load_recordings,
)


@pytest.fixture()
def ind(tmp_path: Path) -> IndFixture:
    return write_ind_fixture(tmp_path / "ind", recordings=("00", "07"), seed=3)


def _rewrite(path: Path, edit) -> None:
    """Apply ``edit(rows) -> rows`` to a CSV file's rows (header included), writing fields unquoted."""
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    path.write_text("".join(",".join(r) + "\n" for r in edit(rows)))  # unquoted, as inD writes


def _set_line(path: Path, line: int, column: str, value: str) -> None:
    """Set ``column`` on file line ``line`` (1-based, header = 1)."""

    def edit(rows):
        rows[line - 1][rows[0].index(column)] = value
        return rows

    _rewrite(path, edit)


# ------------------------------------------------------------------------------------------ round trip
def test_round_trip_positions_frames_labels_units(ind: IndFixture) -> None:
    for rid, truth in ind.recordings.items():
        scene = load_recording(ind.folder, rid, classes=None)
        assert scene.scene_id == f"ind:{rid}" and scene.dataset == "ind"
        assert scene.fps == 25.0
        assert scene.meters_per_pixel == pytest.approx(truth.ortho_px_to_meter * 12)
        assert scene.image_size == truth.image_size
        assert scene.metadata["locationId"] == truth.location_id
        assert scene.metadata["orthoPxToMeter"] == truth.ortho_px_to_meter
        assert scene.metadata["recording_id"] == rid
        by_id = {t.agent_id: t for t in scene.tracks}
        assert set(by_id) == set(truth.tracks)
        for tid, expected in truth.tracks.items():
            track = by_id[tid]
            np.testing.assert_array_equal(track.frames, expected.frames)
            assert track.frames.dtype == np.int64
            np.testing.assert_allclose(track.positions[:, 0], expected.xy[:, 0], atol=1e-9)
            np.testing.assert_allclose(track.positions[:, 1], -expected.xy[:, 1], atol=1e-9)  # y up -> y down
            assert track.label == IND_CLASS_MAP[expected.ind_class]
            assert scene.metadata["ind_class"][tid] == expected.ind_class


def test_pixels_match_the_official_background_mapping(ind: IndFixture) -> None:
    truth = ind.recordings["07"]
    scene = load_recording(ind.folder, "07", classes=None)
    for track in scene.tracks:
        xy = truth.tracks[track.agent_id].xy
        official = np.column_stack([xy[:, 0], -xy[:, 1]]) / truth.ortho_px_to_meter / 12
        np.testing.assert_allclose(scene.to_pixels(track.positions), official, rtol=1e-12)
    # Track 0 walks over the top border: kept, with negative image rows.
    assert scene.to_pixels(scene.tracks[0].positions)[:, 1].min() < 0
    assert scene.reference_image.shape == (*truth.image_size, 3)
    assert scene.extent_m == pytest.approx((1000 * 0.00814 * 12, 750 * 0.00814 * 12))


def test_present_at_frame(ind: IndFixture) -> None:
    truth = ind.recordings["00"]
    scene = load_recording(ind.folder, "00", classes=None)
    frame = int(truth.tracks[0].frames[10])
    idx, pos = scene.present(frame)
    alive = {tid for tid, t in truth.tracks.items() if frame in set(t.frames.tolist())}
    assert {scene.tracks[i].agent_id for i in idx} == alive
    k = next(j for j, i in enumerate(idx) if scene.tracks[i].agent_id == 0)
    np.testing.assert_allclose(pos[k], truth.tracks[0].xy[10] * [1, -1])


# ------------------------------------------------------------------------------------------ classes
def test_default_keeps_pedestrians_only(ind: IndFixture) -> None:
    scene = load_recording(ind.folder, "00")
    peds = {tid for tid, t in ind.recordings["00"].tracks.items() if t.ind_class == "pedestrian"}
    assert {t.agent_id for t in scene.tracks} == peds
    assert {t.label for t in scene.tracks} == {"Pedestrian"}


@pytest.mark.parametrize(
    ("classes", "labels"),
    [
        (("car", "truck_bus"), {"Car", "Bus"}),
        ("bicycle", {"Biker"}),
        ("Bus", {"Bus"}),
        (("Biker", "Pedestrian"), {"Biker", "Pedestrian"}),
    ],
)
def test_class_filter_by_ind_class_or_project_label(ind: IndFixture, classes, labels) -> None:
    scene = load_recording(ind.folder, "00", classes=classes)
    assert {t.label for t in scene.tracks} == labels


def test_unknown_filter_class_is_rejected(ind: IndFixture) -> None:
    with pytest.raises(ValueError, match="unknown class 'dog'"):
        load_recording(ind.folder, "00", classes=("dog",))


# ------------------------------------------------------------------------------------------ layout
def test_folder_layouts_and_listing(tmp_path: Path) -> None:
    fx = write_ind_fixture(tmp_path / "ind" / "data", recordings=("00", "07", "18"))
    for folder in (tmp_path, tmp_path / "ind", tmp_path / "ind" / "data"):
        assert list_recordings(folder) == ["00", "07", "18"]
    scene = load_recording(tmp_path / "ind", 18)
    assert scene.scene_id == "ind:18" and scene.metadata["split"] == "train"
    assert len(scene.tracks) == sum(t.ind_class == "pedestrian" for t in fx.recordings["18"].tracks.values())


def test_incomplete_recording_is_not_listed(ind: IndFixture) -> None:
    (ind.folder / "07_background.png").unlink()
    assert list_recordings(ind.folder) == ["00"]
    with pytest.raises(DataNotFoundError, match=r"07_background\.png is missing.*Available: 00"):
        load_recording(ind.folder, "07")


def test_missing_recording_lists_available(ind: IndFixture) -> None:
    with pytest.raises(
        DataNotFoundError, match=r"inD recording 05: .*05_recordingMeta\.csv is missing.*00, 07"
    ):
        load_recording(ind.folder, "05")


def test_folder_without_recordings(tmp_path: Path) -> None:
    (tmp_path / "other").mkdir()
    with pytest.raises(DataNotFoundError, match=r"no inD recordings.*Available: other"):
        list_recordings(tmp_path)


def test_split_helpers(tmp_path: Path) -> None:
    assert IND_TEST_RECORDINGS == tuple(f"{i:02d}" for i in range(7))
    assert IND_TRAIN_RECORDINGS == tuple(f"{i:02d}" for i in range(7, 33))
    assert ind_split("all") == IND_TEST_RECORDINGS + IND_TRAIN_RECORDINGS
    write_ind_fixture(
        tmp_path / "ind", recordings=("01", "07", "08"), n_peds=2, n_cars=0, n_bikes=0, n_trucks=0
    )
    assert [s.scene_id for s in load_recordings(tmp_path, "test")] == ["ind:01"]
    assert [s.metadata["split"] for s in load_recordings(tmp_path, "train")] == ["train", "train"]
    with pytest.raises(ValueError, match="unknown inD split"):
        ind_split("val")


def test_semantic_mask_is_optional(ind: IndFixture) -> None:
    assert not load_recording(ind.folder, "00").has_semantic_map
    mask = np.zeros(ind.recordings["00"].image_size, np.uint8)
    mask[:, 500:] = 2
    (ind.folder.parent / "ind_semantic").mkdir()
    cv2.imwrite(str(ind.folder.parent / "ind_semantic" / "00_mask.png"), mask)
    scene = load_recording(ind.folder, "00")
    np.testing.assert_array_equal(scene.semantic_labels, mask)
    assert scene.semantic_map().shape == (6, *mask.shape)
    assert not load_recording(ind.folder, "07").has_semantic_map


# ------------------------------------------------------------------------------------------ tolerance
def test_extra_and_reordered_columns_are_accepted(ind: IndFixture) -> None:
    before = load_recording(ind.folder, "07", classes=None)

    def shuffle(rows):
        order = list(reversed(range(len(rows[0]))))
        return [[r[i] for i in order] + (["extra"] if n == 0 else ["x"]) for n, r in enumerate(rows)]

    for kind in ("tracks", "tracksMeta", "recordingMeta"):
        _rewrite(ind.folder / f"07_{kind}.csv", shuffle)
    after = load_recording(ind.folder, "07", classes=None)
    assert [t.agent_id for t in after.tracks] == [t.agent_id for t in before.tracks]
    for a, b in zip(after.tracks, before.tracks, strict=True):
        assert a.label == b.label
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.positions, b.positions)
    assert after.meters_per_pixel == before.meters_per_pixel and after.metadata["extra"] == "x"


def test_shuffled_rows_crlf_and_blank_lines_are_accepted(ind: IndFixture) -> None:
    before = load_recording(ind.folder, "00", classes=None)
    path = ind.folder / "00_tracks.csv"
    lines = path.read_text().splitlines()
    body = lines[1:]
    np.random.default_rng(0).shuffle(body)
    path.write_bytes(("\r\n".join([lines[0], *body[:5], "", *body[5:]]) + "\r\n\r\n").encode())
    after = load_recording(ind.folder, "00", classes=None)
    for a, b in zip(after.tracks, before.tracks, strict=True):
        np.testing.assert_array_equal(a.frames, b.frames)
        np.testing.assert_array_equal(a.positions, b.positions)


# ------------------------------------------------------------------------------------------ malformed
def test_missing_columns_name_file_and_columns(ind: IndFixture) -> None:
    _rewrite(ind.folder / "00_tracks.csv", lambda rows: [r[:4] + r[6:] for r in rows])  # drop x/yCenter
    with pytest.raises(
        DataFormatError, match=r"00_tracks\.csv, line 1: missing column\(s\) xCenter, yCenter"
    ):
        load_recording(ind.folder, "00")


def test_missing_class_column(ind: IndFixture) -> None:
    _rewrite(ind.folder / "07_tracksMeta.csv", lambda rows: [r[:-1] for r in rows])
    with pytest.raises(DataFormatError, match=r"07_tracksMeta\.csv, line 1: missing column\(s\) class"):
        load_recording(ind.folder, "07")


@pytest.mark.parametrize("column", ["xCenter", "frame", "trackId"])
def test_bad_number_names_file_and_line(ind: IndFixture, column: str) -> None:
    _set_line(ind.folder / "00_tracks.csv", 17, column, "12,5")  # a decimal comma: one field too many
    with pytest.raises(
        DataFormatError, match=r"00_tracks\.csv, line 17: 18 fields, the header has 17 \(expected"
    ):
        load_recording(ind.folder, "00")


@pytest.mark.parametrize("value", ["abc", "", "1.2.3"])
def test_non_numeric_field_names_file_line_and_format(ind: IndFixture, value: str) -> None:
    _set_line(ind.folder / "00_tracks.csv", 42, "yCenter", value)
    with pytest.raises(DataFormatError) as err:
        load_recording(ind.folder, "00")
    assert err.value.line == 42 and err.value.path.name == "00_tracks.csv"
    assert f"column yCenter: {value!r} is not a number" in str(err.value)
    assert "expected 17 comma-separated fields" in str(err.value)


def test_short_row_names_line(ind: IndFixture) -> None:
    _rewrite(ind.folder / "07_tracks.csv", lambda rows: [*rows[:9], rows[9][:5], *rows[10:]])
    with pytest.raises(DataFormatError, match=r"07_tracks\.csv, line 10: 5 fields, the header has 17"):
        load_recording(ind.folder, "07")


def test_non_numeric_ignored_column_is_tolerated(ind: IndFixture) -> None:
    _set_line(ind.folder / "00_tracks.csv", 5, "heading", "n/a")
    assert load_recording(ind.folder, "00").tracks


def test_non_integer_frame_and_nan_position(ind: IndFixture) -> None:
    _set_line(ind.folder / "00_tracks.csv", 8, "frame", "80.5")
    with pytest.raises(DataFormatError, match=r"00_tracks\.csv, line 8: frame 80\.5 is not an integer"):
        load_recording(ind.folder, "00", classes=None)
    _set_line(ind.folder / "00_tracks.csv", 8, "frame", "80")
    _set_line(ind.folder / "00_tracks.csv", 9, "xCenter", "nan")
    with pytest.raises(DataFormatError, match=r"line 9: xCenter/yCenter is not finite"):
        load_recording(ind.folder, "00", classes=None)


def test_unknown_class_names_line(ind: IndFixture) -> None:
    _set_line(ind.folder / "07_tracksMeta.csv", 3, "class", "tram")
    with pytest.raises(DataFormatError, match=r"07_tracksMeta\.csv, line 3: unknown class 'tram' of track 1"):
        load_recording(ind.folder, "07")


def test_track_missing_from_tracks_meta(ind: IndFixture) -> None:
    _rewrite(ind.folder / "00_tracksMeta.csv", lambda rows: [rows[0], *rows[2:]])  # drop track 0
    with pytest.raises(
        DataFormatError, match=r"00_tracks\.csv, line 2: track 0 is not in the tracksMeta file"
    ):
        load_recording(ind.folder, "00")


def test_duplicated_frame_names_line(ind: IndFixture) -> None:
    _rewrite(ind.folder / "00_tracks.csv", lambda rows: [*rows[:6], rows[5], *rows[6:]])
    with pytest.raises(DataFormatError, match=r"00_tracks\.csv, line 7: track 0 has frame \d+ twice"):
        load_recording(ind.folder, "00")


@pytest.mark.parametrize("value", ["0", "-25", "fast"])
def test_frame_rate_must_be_positive(ind: IndFixture, value: str) -> None:
    _set_line(ind.folder / "00_recordingMeta.csv", 2, "frameRate", value)
    with pytest.raises(
        DataFormatError, match=r"00_recordingMeta\.csv, line 2: frameRate must be a positive number"
    ):
        load_recording(ind.folder, "00")


def test_background_must_be_a_png(ind: IndFixture) -> None:
    (ind.folder / "00_background.png").write_bytes(b"GIF89a" + bytes(40))
    with pytest.raises(DataFormatError, match=r"00_background\.png: not a PNG file"):
        load_recording(ind.folder, "00")


def test_empty_tracks_file_gives_no_tracks(ind: IndFixture) -> None:
    path = ind.folder / "00_tracks.csv"
    path.write_text(path.read_text().splitlines()[0] + "\n")
    assert load_recording(ind.folder, "00").tracks == []


# ------------------------------------------------------------------------------------------ the fixture
def test_fixture_follows_the_official_format(ind: IndFixture) -> None:
    folder = ind.folder
    with (folder / "00_tracks.csv").open() as f:
        rows = list(csv.DictReader(f))
    with (folder / "00_tracksMeta.csv").open() as f:
        meta = {int(r["trackId"]): r for r in csv.DictReader(f)}
    assert list(rows[0]) == TRACKS_HEADER and list(next(iter(meta.values()))) == TRACKS_META_HEADER
    assert (folder / "00_recordingMeta.csv").read_text().splitlines()[0].split(",") == RECORDING_META_HEADER
    for r in rows:
        m = meta[int(r["trackId"])]
        assert int(r["trackLifetime"]) == int(r["frame"]) - int(m["initialFrame"])
    for m in meta.values():
        assert int(m["numFrames"]) == int(m["finalFrame"]) - int(m["initialFrame"]) + 1
    track0 = [r for r in rows if r["trackId"] == "0"]
    x = np.array([float(r["xCenter"]) for r in track0])
    vx = np.array([float(r["xVelocity"]) for r in track0])
    np.testing.assert_allclose(np.diff(x) * 25, (vx[1:] + vx[:-1]) / 2, atol=0.05)
