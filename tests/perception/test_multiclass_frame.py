"""MultiClassFrame and the per-class fields of Frame (object_class, gt_boxes)."""

import numpy as np
import pytest

from perception.io import Frame, MultiClassFrame


def _frame(object_class="pedestrian", **kw):
    probs = np.zeros((2, 8, 8), np.float32)
    base = dict(probs=probs, gt_occupancy=probs > 0, gt_objects=[np.zeros((1, 2))] * 2,
                sequence="s", ego_speed=3.0, origin=(3.5, 3.5), object_class=object_class)
    base.update(kw)
    return Frame(**base)


def test_gt_boxes_default_radius_is_half_the_diagonal():
    boxes = [np.array([[0.3, 4.5, 1.9]])] * 2
    f = _frame("vehicle", gt_boxes=boxes)
    assert f.object_class == "vehicle"
    np.testing.assert_allclose(f.gt_radii[0], [0.5 * np.sqrt(4.5 ** 2 + 1.9 ** 2)])


@pytest.mark.parametrize("boxes, match", [
    ([np.array([[0.0, 4.5, 0.0]])] * 2, "gt_boxes"),
    ([np.array([[np.nan, 4.5, 1.9]])] * 2, "gt_boxes"),
    ([np.zeros((2, 3))] * 2, "gt_boxes"),
    ([np.zeros((1, 3))], "gt_boxes"),
])
def test_bad_gt_boxes_name_the_argument(boxes, match):
    with pytest.raises(ValueError, match=match):
        _frame("vehicle", gt_boxes=boxes)


def test_unknown_class_is_named():
    with pytest.raises(ValueError, match="object_class"):
        _frame("bicycle")


def test_layers_by_class_and_shared_fields():
    ped, car = _frame(), _frame("vehicle", gt_boxes=[np.array([[0.0, 4.0, 2.0]])] * 2)
    mc = MultiClassFrame([ped, car])
    assert mc.classes == ("pedestrian", "vehicle")
    assert mc.for_class("vehicle") is car and mc.for_class("pedestrian") is ped
    assert (mc.sequence, mc.ego_speed, mc.n_timesteps, mc.shape) == ("s", 3.0, 2, (8, 8))
    with pytest.raises(ValueError, match="name"):
        MultiClassFrame([ped]).for_class("vehicle")


def test_layers_that_disagree_are_refused():
    with pytest.raises(ValueError, match="object class once"):
        MultiClassFrame([_frame(), _frame()])
    with pytest.raises(ValueError, match="ego_speed"):
        MultiClassFrame([_frame(), _frame("vehicle", ego_speed=1.0)])
    with pytest.raises(ValueError, match="at least one"):
        MultiClassFrame([])
    with pytest.raises(TypeError, match="layers"):
        MultiClassFrame(_frame())


def test_renaming_the_drive_renames_every_layer():
    mc = MultiClassFrame([_frame(), _frame("vehicle")])
    mc.sequence = "crowd/s"
    assert [layer.sequence for layer in mc.layers] == ["crowd/s", "crowd/s"]
    with pytest.raises(ValueError, match="sequence"):
        mc.sequence = ""
