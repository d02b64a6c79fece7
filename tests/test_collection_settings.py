"""Collection settings that change what a demonstration shows (``recovery``, ``yaw_rate``) are
recorded in the dataset's index and never mixed: resuming a collection with another setting,
or with the setting left out, is refused, and a plain collection records nothing."""
import pytest

import sim
from sim.data import DatasetError, DemoDataset, read_index

# setting -> (task, the collect() keyword's value, the index key, the value it records, another
# value the same collection must refuse, a value no collection accepts, extra collect() keywords)
SETTINGS = {
    "recovery": ("place", True, "recovery", True, None, "yes", {"seed_start": sim.RECOVERY_SEED_BASE}),
    "yaw_rate": ("align", 0.1, "expert_yaw_rate", 0.1, 0.2, 2.0, {}),
}


@pytest.mark.parametrize("name", sorted(SETTINGS))
def test_a_setting_is_recorded_and_never_mixed(tmp_path, name):
    task, value, key, recorded, other, bad, extra = SETTINGS[name]
    root = tmp_path / f"{task}-absolute-{name}"
    kw = dict(control="absolute", workers=1, progress=False)
    s = sim.collect.collect(task, 2, root, **kw, **extra, **{name: value})
    assert s["demos"] == 2 and read_index(root)[key] == recorded
    assert len(DemoDataset([str(root)], horizon=4)) > 0
    with pytest.raises(DatasetError, match=key):              # resumed without the setting
        sim.collect.collect(task, 3, root, **kw)
    plain = tmp_path / f"{task}-absolute"
    sim.collect.collect(task, 1, plain, **kw)
    assert key not in read_index(plain)
    with pytest.raises(DatasetError, match=key):              # a plain collection resumed with it
        sim.collect.collect(task, 2, plain, **kw, **{name: other if other is not None else value})
    with pytest.raises(ValueError, match=name):
        sim.collect.collect(task, 1, tmp_path / "x", **{name: bad})
