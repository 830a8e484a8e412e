"""The oracle edit and inversion measurements (edit_eval.py) on the untrained tiny model: the protocol,
not the figures."""

import numpy as np

from nfe_engine.camera import Camera
from nfe_engine.evaluation.edit_eval import EDIT_LABELS, evaluate_edits, evaluate_inversion, fraction_grid_iou
from nfe_engine.labels import label_index
from nfe_engine.synthetic.world import SyntheticWorld


def test_edit_target_is_the_models_mask_with_the_oracles_change(tiny_engine):
    summary, cases = evaluate_edits(tiny_engine, edits=("add_glasses",), steps=1, size=64, min_pixels=10)
    (case,) = cases
    world = SyntheticWorld()
    cam = Camera.orbit(summary["yaw"], 0.0)
    truth = world.render([world.params(case.seed), world.params(case.seed, edits=("add_glasses",))], [cam, cam], 64)[
        "labels"
    ]
    glasses = label_index("glasses")
    changed = (truth[0] != truth[1]) & (
        (truth[0] == glasses) | (truth[1] == glasses)
    )  # only the edit's labels are painted
    assert changed.sum() >= 10 and case.figures["changed_pixels"] == changed.sum()
    assert np.array_equal(case.target[changed], truth[1][changed])
    assert np.array_equal(case.target[~changed], case.source_mask[~changed])
    assert len(case.views) == 3 and case.views[0].shape == (64, 64, 3)
    assert 0.0 <= summary["mean"]["iou_edited_view"] <= 1.0  # the target always carries the label
    for key in ("iou_30deg", "iou_30deg_unedited_model_vs_world"):  # None where neither mask has it
        assert summary["mean"][key] is None or 0.0 <= summary["mean"][key] <= 1.0
    assert summary["cases"][0]["label"] == EDIT_LABELS["add_glasses"] == "glasses"


def test_inversion_measures_input_and_side_views(tiny_engine):
    result = evaluate_inversion(tiny_engine, seeds=(900_150,), size=64, w_steps=1, wplus_steps=0, tune_steps=0)
    row = result["heads"][0]
    assert 5 < row["psnr_input_view"] < 60 and 5 < row["psnr_30deg"] < 60


def test_an_opened_mouth_paints_the_mouth_and_the_moved_lip_but_not_the_hair():
    from nfe_engine.evaluation.edit_eval import _changed

    L = label_index
    before = np.array([[L("lip"), L("skin"), L("hair"), L("skin")]])
    after = np.array([[L("mouth"), L("lip"), L("background"), L("skin")]])
    assert _changed(before, after, "open_mouth").tolist() == [[True, True, False, False]]
    assert _changed(before, after, "hair_longer").tolist() == [[False, False, True, False]]


def test_iou_of_two_empty_masks_is_undefined_and_left_out_of_means():
    from nfe_engine.evaluation.edit_eval import _iou, _mean

    empty, one = np.zeros((2, 2), bool), np.eye(2, dtype=bool)
    assert _iou(empty, empty) is None and _iou(one, one) == 1.0 and _iou(one, empty) == 0.0
    assert _mean([None, 0.5, 1.0]) == 0.75 and _mean([None, None]) is None


def test_a_grown_or_moved_part_is_painted_whole_where_the_edited_head_has_it():
    from nfe_engine.evaluation.edit_eval import paint_target

    L = label_index
    model = np.array([[L("skin"), L("skin"), L("nose"), L("skin"), L("nose")]])  # a faint nose, one pixel astray
    before = np.array([[L("skin"), L("nose"), L("nose"), L("skin"), L("skin")]])
    after = np.array([[L("nose"), L("nose"), L("nose"), L("skin"), L("skin")]])  # the nose grew by a ring
    assert paint_target(model, before, after, "bigger_nose").tolist() == [[L("nose")] * 3 + [L("skin")] * 2]
    hair = np.array([[L("hair"), L("skin"), L("skin"), L("skin"), L("skin")]])
    longer = np.array([[L("hair"), L("hair"), L("skin"), L("skin"), L("skin")]])
    assert paint_target(model, hair, longer, "hair_longer").tolist() == [
        [L("skin"), L("hair"), L("nose"), L("skin"), L("nose")]
    ]


def test_fraction_grid_iou_is_how_far_a_coarse_ray_grid_blurs_a_shape():
    target = np.zeros((64, 64), np.uint8)
    target[16:48, 8:40] = 3  # a block on cell borders of a 16 x 16 grid: drawn but for its corner pixels
    assert 0.99 < fraction_grid_iou(target, 3, 16) < 1.0
    line = np.zeros((64, 64), np.uint8)
    line[30, 10:50] = 3  # one pixel thick: a quarter of each cell it crosses, which the grid cannot draw
    assert fraction_grid_iou(line, 3, 16) == 0.0
    assert fraction_grid_iou(line, 3, 64) == 1.0  # a ray per pixel draws it
    line[31] = line[30]  # two pixels thick: whole cells of a 32 x 32 grid, half cells of a 16 x 16 one
    assert fraction_grid_iou(line, 3, 32) == 1.0 and fraction_grid_iou(line, 3, 16) < 1.0
    assert fraction_grid_iou(target, 5, 16) is None  # neither has the label
