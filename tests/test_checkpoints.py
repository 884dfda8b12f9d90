import json
from dataclasses import replace

import pytest

from advgym.data.checkpoints import CheckpointEntry, index_path, read_index, write_index

ENTRY = {"path": "ckpt-000001000.zip", "timesteps": 1000, "progress": 0.5, "noise": 0.25}


def write(directory, entries):
    index_path(directory).write_text(json.dumps(entries))


def test_round_trip_in_the_callbacks_format(tmp_path):
    entries = [CheckpointEntry("ckpt-000001000.zip", 1000, 0.5), CheckpointEntry("ckpt-000002000.zip", 2000, 1.0)]
    path = write_index(tmp_path, entries)
    assert path == tmp_path / "index.json"
    assert json.loads(path.read_text())[0] == {"path": "ckpt-000001000.zip", "timesteps": 1000, "progress": 0.5,
                                               "noise": 0.0}  # fmt: skip
    read = read_index(tmp_path)
    assert read == entries
    assert [e.path for e in read] == [tmp_path / "ckpt-000001000.zip", tmp_path / "ckpt-000002000.zip"]
    assert read[1].theta.tolist() == [1.0, 0.0]


def test_entries_are_written_by_file_name_wherever_they_were_read(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    write(tmp_path / "a", [ENTRY])
    moved = [replace(e, progress=0.25) for e in read_index(tmp_path / "a")]
    write_index(tmp_path / "b", moved)
    (entry,) = read_index(tmp_path / "b")
    assert entry.path == tmp_path / "b" / "ckpt-000001000.zip" and entry.progress == 0.25 and entry.noise == 0.25


def test_noise_defaults_to_zero(tmp_path):
    write(tmp_path, [{k: v for k, v in ENTRY.items() if k != "noise"}])
    assert read_index(tmp_path)[0].noise == 0.0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"path": "../../x.zip"}, "'path' must be a file name in the index's directory, got '../../x.zip'"),
        ({"path": "sub/x.zip"}, "must be a file name"),
        ({"path": "/tmp/x.zip"}, "must be a file name"),
        ({"path": ".."}, "must be a file name"),
        ({"path": 3}, "must be a file name"),
        ({"timesteps": 1.5}, "'timesteps' must be a non-negative integer, got 1.5"),
        ({"timesteps": True}, "'timesteps' must be a non-negative integer"),
        ({"timesteps": -1}, "'timesteps' must be a non-negative integer"),
        ({"progress": "0.5"}, "'progress' must be a number in \\[0, 1\\], got '0.5'"),
        ({"progress": 1.5}, "'progress' must be a number in \\[0, 1\\]"),
        ({"progress": float("nan")}, "'progress' must be a number in \\[0, 1\\]"),
        ({"noise": None}, "'noise' must be a number in \\[0, 1\\], got None"),
    ],
)
def test_a_bad_entry_is_a_one_line_value_error_naming_it(tmp_path, change, message):
    write(tmp_path, [ENTRY, {**ENTRY, **change}])
    with pytest.raises(ValueError, match=message) as error:
        read_index(tmp_path)
    assert "entry 1" in str(error.value) and str(tmp_path / "index.json") in str(error.value)
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("{not json", "not valid JSON"),
        ('{"path": "ckpt.zip"}', "expected a list of entries, got dict"),
        ('["ckpt.zip"]', "entry 0 is not a checkpoint index entry"),
        ('[{"path": "ckpt.zip", "noise": 0.0}]', r"entry 0 lacks \['timesteps', 'progress'\]"),
    ],
)
def test_a_file_that_is_not_an_index_is_a_value_error(tmp_path, content, message):
    index_path(tmp_path).write_text(content)
    with pytest.raises(ValueError, match=message):
        read_index(tmp_path)


def test_a_missing_index_says_what_writes_one(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"index\.json not found.*AVFDataCallback\(checkpoint_freq"):
        read_index(tmp_path)
