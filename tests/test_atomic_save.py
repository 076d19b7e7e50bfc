"""A failed save never destroys the previous file: EPR.save and save_replay_buffer write a temporary file and replace."""

import errno
import os
import pickle

import pytest
import torch as th
from stable_baselines3.common import save_util

from sb3_epr import EPR


def full_disk_after_partial_write(real):
    """A writer that writes half of what it was given, then fails as a full disk does."""

    def write(obj, file, *args, **kwargs):
        real(obj, file, *args, **kwargs)  # the bytes reach the file...
        raise OSError(errno.ENOSPC, "No space left on device")  # ...then the disk is full

    return write


def test_failed_save_keeps_the_previous_model(small_kwargs, tmp_path, monkeypatch):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs)
    model.learn(80)
    path = tmp_path / "model.zip"
    model.save(path)
    os.chmod(path, 0o640)
    before = {name: value.clone() for name, value in EPR.load(path, device="cpu").policy.state_dict().items()}
    size = path.stat().st_size

    model.learn(80, reset_num_timesteps=False)  # the parameters move on
    # the third th.save of the archive (a later state dict) fails after writing its bytes
    calls = {"n": 0}
    real_save = th.save

    def failing_save(obj, file, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            return full_disk_after_partial_write(real_save)(obj, file, *args, **kwargs)
        return real_save(obj, file, *args, **kwargs)

    monkeypatch.setattr(save_util.th, "save", failing_save)
    with pytest.raises(OSError, match="No space left"):
        model.save(path)
    monkeypatch.undo()
    assert calls["n"] == 3

    assert path.stat().st_size == size
    loaded = EPR.load(path, device="cpu")
    for name, value in loaded.policy.state_dict().items():
        assert th.equal(value, before[name]), name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]  # no temporary file left

    model.save(path)  # a save that succeeds replaces it, keeping the file's permissions
    assert oct(path.stat().st_mode & 0o777) == oct(0o640)
    after = EPR.load(path, device="cpu").policy.state_dict()
    assert any(not th.equal(value, before[name]) for name, value in after.items())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.zip"]


def test_save_without_suffix_and_into_a_new_folder(small_kwargs, tmp_path):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs)
    model.save(tmp_path / "new" / "folder" / "model")
    assert (tmp_path / "new" / "folder" / "model.zip").is_file()
    model.save_replay_buffer(str(tmp_path / "buffer"))
    assert (tmp_path / "buffer.pkl").is_file()
    (tmp_path / "folder.zip").mkdir()
    with pytest.raises(IsADirectoryError):
        model.save(tmp_path / "folder.zip")  # a folder is not replaced


def test_failed_replay_buffer_save_keeps_the_previous_buffer(small_kwargs, tmp_path, monkeypatch):
    model = EPR("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs)
    model.learn(60)
    path = tmp_path / "buffer.pkl"
    model.save_replay_buffer(path)
    saved_size = model.replay_buffer.size()
    model.learn(60, reset_num_timesteps=False)
    assert model.replay_buffer.size() > saved_size

    def half_pickle(obj, file, *args, **kwargs):
        data = pickle.dumps(obj, *args, **kwargs)
        file.write(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(save_util.pickle, "dump", half_pickle)
    with pytest.raises(OSError, match="No space left"):
        model.save_replay_buffer(path)
    monkeypatch.undo()

    fresh = EPR("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs)
    fresh.load_replay_buffer(path)
    assert fresh.replay_buffer.size() == saved_size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["buffer.pkl"]
