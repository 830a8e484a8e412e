"""Both training stages run, log, checkpoint and resume (a couple of steps on the tiny preset)."""

import dataclasses
import json
import os
import time

import numpy as np
import pytest
import torch

from nfe_engine.engine import Engine
from nfe_engine.errors import CheckpointError, NFEError
from nfe_engine.evaluation.base_eval import evaluate_base
from nfe_engine.formats.model_file import file_digest, load_model, save_model
from nfe_engine.model.config import preset
from nfe_engine.model.generator import TriPlaneGenerator
from nfe_engine.training.base import BaseTrainConfig, train_base, view_targets
from nfe_engine.training.configs import IMAGE_TERMS, WorldTrainConfig
from nfe_engine.training.finetune import FinetuneConfig, disentangled_copy, train_finetune
from nfe_engine.training.grow import grow_planes
from nfe_engine.training.loop import (
    Deadline,
    Progress,
    load_checkpoint,
    loss_curve_png,
    param_groups,
    save_checkpoint,
    set_cosine_lr,
    start_run,
    stop_together,
)
from nfe_engine.training.parser import EMBEDDED_PARSER
from nfe_engine.training.view_sets import LiveViews, ViewSet, render_view_set
from nfe_engine.training.world import patch_targets, train_world


def test_checkpoint_round_trip_restores_rng_and_optimiser(tmp_path):
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters())
    net(torch.randn(4, 3)).sum().backward()
    opt.step()
    rng = np.random.default_rng(5)
    save_checkpoint(tmp_path / "c.pt", 7, {"net": net}, {"net": opt}, rng, {"note": "x"})
    expected = rng.random(3)
    torch_expected = torch.rand(2)
    net2 = torch.nn.Linear(3, 2)
    opt2 = torch.optim.Adam(net2.parameters())
    rng2 = np.random.default_rng(0)
    torch.manual_seed(123)
    step, extra, exact = load_checkpoint(tmp_path / "c.pt", {"net": net2}, {"net": opt2}, rng2)
    assert step == 7 and extra == {"note": "x"} and exact
    assert torch.equal(net.weight, net2.weight)
    assert opt2.state_dict()["state"][0]["step"] == 1
    np.testing.assert_array_equal(rng2.random(3), expected)
    assert torch.equal(torch.rand(2), torch_expected)  # torch RNG restored to the saved state
    torch.load(tmp_path / "c.pt", weights_only=True)  # loadable without executing code


def test_mapping_learns_at_the_scaled_rate():
    """The base trainer's mapping FC layers get lr x scale (EG3D's lr_multiplier 0.01 undone), the cosine
    schedule applies to every group, and each trainable parameter is in exactly one group."""
    G = TriPlaneGenerator(dataclasses.replace(preset("tiny"), disentangled=False))
    G.superresolution.requires_grad_(False)
    groups = param_groups(G, {"backbone.mapping.fc": 100.0})
    opt = torch.optim.Adam(groups, lr=1.0)
    by_scale = {g["lr_scale"]: {id(p) for p in g["params"]} for g in opt.param_groups}
    mapping = G.backbone.mapping
    assert by_scale[100.0] == {id(p) for p in mapping.parameters()} - {
        id(p) for p in mapping.embed.parameters()
    }  # embed: lr_mul 1
    trainable = {id(p) for p in G.parameters() if p.requires_grad}
    assert set().union(*by_scale.values()) == trainable and sum(map(len, by_scale.values())) == len(trainable)
    assert set_cosine_lr(opt, 2e-3, 50, 100) == pytest.approx(1e-3)
    assert {g["lr_scale"]: g["lr"] for g in opt.param_groups} == pytest.approx({1.0: 1e-3, 100.0: 0.1})


def test_progress_log_and_curve(tmp_path):
    import io

    stream = io.StringIO()
    p = Progress(4, tmp_path / "log.jsonl", every=2, stream=stream)
    for step in range(1, 5):
        p.update(step, {"l1": 1.0 / step, **({"lpips": 0.5} if step % 2 else {})})  # lpips on odd steps only
    lines = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [2, 4]
    assert lines[0]["l1"] == pytest.approx(0.75)
    assert lines[0]["lpips"] == pytest.approx(0.5)  # the mean over the steps that had it
    assert "ETA" in stream.getvalue()
    loss_curve_png(tmp_path / "log.jsonl", tmp_path / "curve.png")
    assert (tmp_path / "curve.png").stat().st_size > 1000


@pytest.fixture(scope="module")
def tiny_views(tmp_path_factory):
    cache = tmp_path_factory.mktemp("views")
    render_view_set(ViewSet(1_000_000, 2, 2, 128, 40.0), cache, workers=1)
    return cache


def test_base_training_runs_resumes_and_saves(tmp_path, tiny_views):
    cfg = BaseTrainConfig(heads=2, views=2, batch=2, steps=1, checkpoint_every=1)
    r1 = train_base(cfg, tmp_path, tiny_views, log=lambda m: None)
    assert r1["steps"] == 1
    r2 = train_base(dataclasses.replace(cfg, steps=4, until=2), tmp_path, tiny_views, log=lambda m: None)
    assert r2["steps"] == 2  # --until: stopped at 2 of a 4-step schedule
    steps = [json.loads(x)["step"] for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2]
    with pytest.raises(
        NFEError, match="other learning-rate groups"
    ):  # one group (factor 1) in the checkpoint, two asked
        train_base(
            dataclasses.replace(cfg, steps=3, mapping_lr_scale=1.0), tmp_path / "one", tiny_views, log=lambda m: None
        )
        train_base(dataclasses.replace(cfg, steps=4), tmp_path / "one", tiny_views, log=lambda m: None)
    assert (tmp_path / "loss_curve.png").exists()
    G, meta = load_model(tmp_path / "base.safetensors")
    assert not G.disentangled
    assert float(G.backbone.mapping.w_avg.abs().sum()) > 0  # tracked as EG3D does, for truncation
    data = render_view_set(ViewSet(1_000_000, 2, 2, 128, 40.0), tiny_views, workers=1)
    figures = evaluate_base(G, data)
    assert figures["views"] == 4 and 0 < figures["psnr"] < 60 and figures["depth_error"] >= 0


def test_a_stop_file_or_the_time_limit_ends_a_run(tmp_path):
    import torch.distributed as dist

    (tmp_path / "STOP").touch()
    assert not Deadline(None, tmp_path, started=time.time() + 5).expired()  # touched before the run began
    assert not Deadline(60, tmp_path / "elsewhere").expired() and Deadline(0, None).expired()
    deadline = Deadline(None, tmp_path, started=time.time() - 5)  # touched while it trains
    assert deadline.expired()
    # every process takes the all-reduce, so a STOP that only some have seen yet stops them all
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'rendezvous'}", rank=0, world_size=1)
    try:
        assert stop_together(deadline) and not stop_together(Deadline(None, tmp_path / "elsewhere"))
    finally:
        dist.destroy_process_group()


def test_nfe_training_makes_a_model_with_labels(tmp_path):
    torch.manual_seed(0)
    G = TriPlaneGenerator(dataclasses.replace(preset("tiny"), disentangled=False))
    save_model(tmp_path / "base.safetensors", G)
    cfg = FinetuneConfig(steps=1, checkpoint_every=1)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "STOP").touch()
    os.utime(tmp_path / "run" / "STOP", (time.time() - 60,) * 2)  # left from an earlier stop: the run goes on
    result = train_finetune(cfg, tmp_path / "base.safetensors", tmp_path / "run", log=lambda m: None)
    assert result["steps"] == 1
    engine = Engine.load(tmp_path / "run" / "nfe.safetensors")
    face = engine.generate(seed=3)
    out = engine.render(face, engine_camera(), size=32, outputs=("rgb", "labels"))
    assert out["labels"].shape == (32, 32)
    _, meta = load_model(tmp_path / "run" / "nfe.safetensors")
    assert json.loads(meta["extra"])["config"]["parser_digest"] == file_digest(EMBEDDED_PARSER)  # which Theta taught it
    with pytest.raises(CheckpointError, match="does not exist"):
        train_finetune(
            dataclasses.replace(cfg, parser=str(tmp_path / "missing.safetensors")),
            tmp_path / "base.safetensors",
            tmp_path / "run4",
        )
    with pytest.raises(NFEError, match="ablation"):
        train_finetune(
            FinetuneConfig(steps=1, ablations=("nonsense",)), tmp_path / "base.safetensors", tmp_path / "run2"
        )
    with pytest.raises(NFEError, match="already a NeRFFaceEditing model"):
        train_finetune(cfg, tmp_path / "run" / "nfe.safetensors", tmp_path / "run3")


def test_nfe_training_with_an_editing_ablation_decoder(tmp_path):
    """--ablation label-branch trains EG3D's decoder (copied from the base) plus a label MLP; a model of
    the other kind is refused as --init, and two decoder ablations at once are refused."""
    torch.manual_seed(0)
    G = TriPlaneGenerator(dataclasses.replace(preset("tiny"), disentangled=False))
    save_model(tmp_path / "base.safetensors", G)
    run = train_finetune(
        FinetuneConfig(steps=1, lr=0.0, ablations=("label-branch",)),
        tmp_path / "base.safetensors",
        tmp_path / "lb",
        log=lambda m: None,
    )
    G_tuned, _ = load_model(run["model"])
    assert G_tuned.cfg.decoder_variant == "label-branch" and torch.equal(
        G_tuned.decoder.net[2].weight, G.decoder.net[2].weight
    )
    with pytest.raises(NFEError, match="'label-branch' decoder"):
        train_finetune(
            FinetuneConfig(steps=1, init=run["model"]),
            tmp_path / "base.safetensors",
            tmp_path / "x",
            log=lambda m: None,
        )
    with pytest.raises(NFEError, match="pick one"):
        train_finetune(
            FinetuneConfig(steps=1, ablations=("label-branch", "shared-decoder")),
            tmp_path / "base.safetensors",
            tmp_path / "y",
        )


def test_training_continues_from_shipped_weights(tmp_path, tiny_views):
    first = train_base(
        BaseTrainConfig(heads=2, views=2, batch=2, steps=1), tmp_path / "a", tiny_views, log=lambda m: None
    )
    G1, _ = load_model(first["model"])
    cfg = BaseTrainConfig(heads=2, views=2, batch=2, steps=1, lr=0.0, init=first["model"])
    G2, _ = load_model(train_base(cfg, tmp_path / "b", tiny_views, log=lambda m: None)["model"])
    assert torch.equal(G1.backbone.synthesis.b4.const, G2.backbone.synthesis.b4.const)  # lr 0: the init weights, kept
    nfe_run = train_finetune(FinetuneConfig(steps=1, lr=0.0), first["model"], tmp_path / "n", log=lambda m: None)
    again = train_finetune(
        FinetuneConfig(steps=1, lr=0.0, init=nfe_run["model"]), first["model"], tmp_path / "n2", log=lambda m: None
    )
    a, _ = load_model(nfe_run["model"])
    b, _ = load_model(again["model"])
    assert torch.equal(a.decoder.geo_net[0].weight, b.decoder.geo_net[0].weight)
    with pytest.raises(NFEError, match="not a NeRFFaceEditing model"):
        train_finetune(
            FinetuneConfig(steps=1, init=first["model"]), first["model"], tmp_path / "n3", log=lambda m: None
        )


def test_disentangled_copy_starts_from_the_base():
    torch.manual_seed(0)
    G = TriPlaneGenerator(dataclasses.replace(preset("tiny"), disentangled=False)).eval()
    G_tuned = disentangled_copy(G).eval()
    ws = torch.randn(1, G.backbone.mapping.num_ws, G.cfg.mapping.w_dim)
    assert torch.equal(G.synthesis(ws), G_tuned.synthesis(ws))
    assert torch.equal(G_tuned.decoder.app_net[2].weight, G.decoder.net[2].weight[1:])


def engine_camera():
    from nfe_engine.camera import Camera

    return Camera.orbit(20, 5)


def test_two_process_training_with_torchrun(tmp_path):
    """`torchrun --nproc-per-node 2` runs the same command with DistributedDataParallel (gloo on the CPU)."""
    import os
    import subprocess
    import sys

    torch.manual_seed(0)
    G = TriPlaneGenerator(dataclasses.replace(preset("tiny"), disentangled=False))
    save_model(tmp_path / "base.safetensors", G)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        "-m",
        "nfe_engine",
        "train",
        "nfe",
        "--base",
        str(tmp_path / "base.safetensors"),
        "--steps",
        "2",
        "--batch",
        "2",
        "--ablation",
        "no-sim",
        "--out",
        str(tmp_path / "run"),
        "--json",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[:3000] + "\n...\n" + proc.stderr[-2000:]
    steps = [json.loads(x)["step"] for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert steps == [2]  # logged once, by rank 0
    assert (tmp_path / "run" / "nfe.safetensors").exists()


RESUME_SCRIPT = """
import json, sys
from pathlib import Path
import torch
from nfe_engine.training.loop import end_distributed, init_distributed, save_checkpoint, start_run
rank, world, _ = init_distributed("cpu")
out, net = Path(sys.argv[1]), torch.nn.Linear(3, 2)
begin = lambda: start_run(out, "net", net, lambda n: None, 1e-3, (0.9, 0.99), 7, rank, world, True, 10, lambda m: None)
_, opt, rng, _, _ = begin()
rng.random(5), torch.rand(5)
save_checkpoint(out / "checkpoint.pt", 3, {"net": net}, {"net": opt}, rng)
torch.distributed.barrier()  # rank 0 has written it
expected = [rng.random(3).tolist(), torch.rand(3).tolist()]
_, _, rng, step, _ = begin()
got = [rng.random(3).tolist(), torch.rand(3).tolist()]
(out / f"rank{rank}.json").write_text(json.dumps({"rank": rank, "step": step, "expected": expected, "got": got}))
end_distributed()
"""


def test_every_process_resumes_its_own_random_streams(tmp_path):
    """Under torchrun each process's RNG states go into the checkpoint (gathered to rank 0), so a resumed
    run of as many processes draws exactly what each process would have drawn next."""
    import os
    import subprocess
    import sys

    (tmp_path / "resume.py").write_text(RESUME_SCRIPT)
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        str(tmp_path / "resume.py"),
        str(tmp_path),
    ]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = {
        r["rank"]: r for r in (json.loads(p.read_text()) for p in tmp_path.glob("rank*.json"))
    }  # a file each: printed lines interleave
    assert sorted(runs) == [0, 1] and all(r["step"] == 3 and r["got"] == r["expected"] for r in runs.values())
    assert runs[0]["expected"][0] != runs[1]["expected"][0] and runs[0]["expected"][1] != runs[1]["expected"][1]
    assert len(torch.load(tmp_path / "checkpoint.pt", weights_only=True)["rank_rngs"]) == 2


def test_each_rank_draws_its_own_batches_after_a_resume(tmp_path):
    """A checkpoint without this process's RNG states (another number of processes, or one from before
    they were kept) gives rank 0 its states back; a resumed rank 1 must not replay rank 0's batches."""
    net = torch.nn.Linear(3, 2)
    model, opt, rng, _, _ = start_run(
        tmp_path, "net", net, lambda n: None, 1e-3, (0.9, 0.99), 7, 0, 1, True, 10, lambda m: None
    )
    rng.random(5)
    save_checkpoint(tmp_path / "checkpoint.pt", 3, {"net": net}, {"net": opt}, rng)
    rank0_next = rng.random(4)
    draws = {}
    for rank in (0, 1):
        _, _, r, step, _ = start_run(
            tmp_path, "net", net, lambda n: None, 1e-3, (0.9, 0.99), 7, rank, 1, True, 10, lambda m: None
        )
        assert step == 3
        draws[rank] = (r.random(4), torch.rand(3))
    assert np.array_equal(draws[0][0], rank0_next)  # rank 0 resumes exactly
    assert not np.array_equal(draws[1][0], rank0_next)
    assert not torch.equal(draws[0][1], draws[1][1])  # ray jitter too


def test_live_views_are_the_cached_views(tiny_views):
    """The world stage renders its views as it draws them: the same pixels, depths, labels and cameras as
    the cached view set of the other stages."""
    vs = ViewSet(1_000_000, 2, 2, 128, 40.0)
    data = render_view_set(vs, tiny_views, workers=1)
    heads, views = np.array([1, 0]), np.array([0, 1])
    live = LiveViews(vs)
    got = live.views(heads, views)
    assert got["seeds"].tolist() == [1_000_001, 1_000_000]
    for key in ("rgb", "depth", "opacity", "labels", "cameras"):
        assert np.array_equal(got[key][:, 0], data[key][heads, views]), key
    assert np.array_equal(live.cameras(heads, views), data["cameras"][heads, views])


def test_world_training_teaches_points_and_images_and_resumes(tmp_path):
    """Two heads' 3-D truth and views rendered as drawn: a grown tiny model trains, checkpoints, resumes;
    image terms can be turned off; a batch larger than the point heads is refused before any work."""
    torch.manual_seed(0)
    G = TriPlaneGenerator(dataclasses.replace(preset("tiny"), disentangled=True))
    save_model(tmp_path / "init.safetensors", G)
    cfg = WorldTrainConfig(
        heads=2,
        views=2,
        batch=2,
        point_heads=2,
        surface_points=256,
        near_points=256,
        free_points=256,
        steps=2,
        checkpoint_every=1,
        init=str(tmp_path / "init.safetensors"),
        plane_resolution=128,
    )
    points = tmp_path / "points"
    log = []
    r1 = train_world(cfg, tmp_path / "run", points, log=log.append)
    assert r1["steps"] == 2 and any("3-D truth: building 1 chunks" in m for m in log)
    rows = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert {"occupancy", "colour", "labels", "l1_raw", "l1", "lpips", "depth", "opacity", "ce", "sim", "patch"} <= set(
        rows[-1]
    )
    r2 = train_world(dataclasses.replace(cfg, steps=3), tmp_path / "run", points, log=log.append)
    assert r2["steps"] == 3  # resumed from step 2's checkpoint
    assert [json.loads(x)["step"] for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()][-1] == 3
    trained, meta = load_model(tmp_path / "run" / "world.safetensors")
    assert trained.disentangled and trained.cfg.synthesis.resolution == 128
    engine = Engine.load(tmp_path / "run" / "world.safetensors")
    assert engine.render(engine.generate(seed=1), engine_camera(), size=32, outputs=("labels",))["labels"].shape == (
        32,
        32,
    )
    points_only = dataclasses.replace(cfg, steps=1, without=IMAGE_TERMS)
    train_world(points_only, tmp_path / "points_only", points, log=log.append)
    row = json.loads((tmp_path / "points_only" / "log.jsonl").read_text())
    assert "occupancy" in row and "l1" not in row  # no image rendered
    with pytest.raises(NFEError, match="--batch 3 is over --point-heads 2"):
        train_world(dataclasses.replace(cfg, batch=3), tmp_path / "bad", points)
    with pytest.raises(NFEError, match="--image-every must be 1 or more"):
        train_world(dataclasses.replace(cfg, image_every=0), tmp_path / "bad", points)
    assert not (tmp_path / "bad").exists()


def test_world_training_renders_every_image_every_steps(tmp_path, monkeypatch):
    """--image-every 2: the points are taught every step, the views rendered every second step only."""
    from nfe_engine.training import world

    torch.manual_seed(0)
    save_model(tmp_path / "init.safetensors", TriPlaneGenerator(dataclasses.replace(preset("tiny"), disentangled=True)))
    cfg = WorldTrainConfig(
        heads=2, views=2, batch=2, point_heads=2, surface_points=64, near_points=64, free_points=64, steps=3,
        checkpoint_every=10, init=str(tmp_path / "init.safetensors"), image_every=2, without=("lpips", "sim"),
    )  # fmt: skip
    rendered, losses = [], []
    targets, terms = world.world_targets, world.world_losses

    def counting_targets(live, heads, views, count, *args):
        rendered.append(count)
        return targets(live, heads, views, count, *args)

    def recording_losses(*args):
        total, parts = terms(*args)
        losses.append(set(parts))
        return total, parts

    monkeypatch.setattr(world, "world_targets", counting_targets)
    monkeypatch.setattr(world, "world_losses", recording_losses)
    assert train_world(cfg, tmp_path / "run", tmp_path / "points")["steps"] == 3
    assert rendered == [2, 0, 2]
    assert "l1" in losses[0] and "l1" not in losses[1] and "occupancy" in losses[1]


def test_grown_planes_start_as_the_upsampled_planes():
    torch.manual_seed(0)
    G = TriPlaneGenerator(dataclasses.replace(preset("tiny"), disentangled=True)).eval()
    H = grow_planes(G, 128).eval()
    z, c = torch.randn(2, G.cfg.mapping.z_dim), torch.from_numpy(engine_camera().label()).float()[None].repeat(2, 1)
    with torch.no_grad():
        small = G.backbone.synthesis(G.backbone.mapping(z, c))
        big = H.backbone.synthesis(H.backbone.mapping(z, c))
        a, b = G(G.backbone.mapping(z, c), c, jitter=False), H(H.backbone.mapping(z, c), c, jitter=False)
    assert big.shape[-1] == 128 and small.shape[-1] == 64
    up = torch.nn.functional.interpolate(small, scale_factor=2, mode="bilinear")
    assert (big - up).abs().mean() < 0.02 * small.abs().mean()
    assert (a["image"] - b["image"]).abs().mean() < 0.01
    with pytest.raises(NFEError, match="larger power of two"):
        grow_planes(G, 96)


def test_a_patch_camera_sees_exactly_its_crop_of_the_view(tiny_views):
    """The world rendered through a patch's camera at the neural size is the patch's target: the same
    pixels as the 128² view's crop (a quarter of the side), or their 2x2 means (half)."""
    from nfe_engine.camera import Camera
    from nfe_engine.synthetic.world import SyntheticWorld

    data = render_view_set(ViewSet(1_000_000, 2, 2, 128, 40.0), tiny_views, workers=1)
    t = view_targets(data, np.array([0, 3]), 32)
    world = SyntheticWorld()
    for seed in range(4):
        p = patch_targets(t, 2, 32, False, np.random.default_rng(seed))
        assert p["patch_raw"].shape == (2, 3, 32, 32) and p["patch_labels"].shape == (2, 32, 32)
        for i, (h, cam) in enumerate([(0, t["camera"][0]), (1, t["camera"][1])]):
            view = Camera(cam[:16].reshape(4, 4).numpy(), p["patch_intrinsics"][i].numpy())
            side = 1 if p["patch_intrinsics"][i, 0, 0] / cam[16] > 3 else 2  # the world's pixels per patch pixel
            r = world.render([SyntheticWorld.params(seed=1_000_000 + h)], [view], 32 * side)
            alpha = torch.from_numpy(r["opacity"][0])[None, None]
            rgb = torch.from_numpy(r["rgb"][0]).permute(2, 0, 1)[None] * alpha
            want = torch.nn.functional.avg_pool2d(rgb, side)[0] * 2 - 1
            assert (want - p["patch_raw"][i]).abs().mean() < 0.01
