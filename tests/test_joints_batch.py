"""Joints between the training batch and DG-BEV's components, on a real training batch.

One tiny synthetic Lyft-rig set is rendered (the cpu_smoke preset's source, method dgbev: IDD, DPA and DIFL on, every
image and BEV augmentation on) and turned into batches by the production ``BatchBuilder`` + ``DGHooks``. Each test
recomputes, from the sampled augmentation and the cameras only (own numpy code, not the functions under test), what a
component must have received:

* IDD: ``depth_scale = f · resize · (704 / W_in) / f_ref`` per camera;
* DIFL: the pseudo-domain labels are the classes of the post-augmentation focal length (704-wide pixels);
* DPA: the camera handed to the network (K, sensor2ego, img_aug) projects every GT box where the warped image shows it;
* the detector: the depth distribution the view transform lifts is a softmax over the depth bins.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dgbev_warp.config import apply_method, apply_override, get_preset
from dgbev_warp.dg.idd import DEFAULT_F_REF
from dgbev_warp.pipeline.batch import BatchBuilder
from dgbev_warp.training.data_setup import build_domain
from dgbev_warp.pipeline.dg_hooks import DGHooks
from dgbev_warp.rigs import get_rig

PAPER_WIDTH = 704  # focal lengths, f_ref and the DIFL thresholds are in pixels of a 704-wide input (paper)
SOURCE = "lyft"  # the cpu_smoke preset trains on the Lyft rig
SEEDS = (0, 1, 2, 3)  # one batch (of both samples) per seed


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    cfg = apply_method(get_preset("cpu_smoke"), "dgbev")
    for o in (f"data.synth_dir={tmp_path_factory.mktemp('synth')}", "data.synth_scenes=1", "data.synth_val_scenes=0",
              "data.synth_samples_per_scene=2", "data.synth_scale=0.05", "model.backbone_width=8",
              "model.context_channels=8", "model.neck_channels=16", "model.depthnet_channels=16",
              "model.bev_channels=16", "model.bev_neck_channels=8", "model.head_channels=8",
              # DPA on all three axes (the preset perturbs pitch only): every joint of the camera update is exercised
              "dpa.yaw_range=0.03", "dpa.pitch_range=0.03", "dpa.roll_range=0.03",
              "data.bev_flip=true"):  # (and the BEV flip, off in the presets)
        apply_override(cfg, o)
    assert cfg.train_dataset == SOURCE and cfg.idd.enabled and cfg.dpa.enabled and cfg.difl.enabled
    d = cfg.data
    assert d.flip and d.rot_range_deg > 0 and d.bev_flip and d.bev_rot_range_deg > 0  # all augmentation on
    dev = torch.device("cpu")
    dom = build_domain(cfg, get_rig(SOURCE), "train", dev, log=lambda *a, **k: None, progress=False)
    hooks = DGHooks(cfg, get_rig(SOURCE), dev)
    builder = BatchBuilder(cfg, get_rig(SOURCE), dev, hooks)
    items = [dom.dataset[i] for i in range(len(dom.dataset))]
    assert len(items) == 2 and all(len(it["gt_labels"]) > 0 for it in items)
    batches = []
    for seed in SEEDS:
        rngs = [np.random.default_rng([seed, i]) for i in range(len(items))]
        host = builder.prepare(items, rngs)
        batches.append((host, builder.finish(host, 16)))
    return cfg, dom, hooks, builder, items, batches


def _resize_and_focal(batch, builder, items):
    """From the batch's cameras alone: the sampled resize factor of each camera (|det| of img_aug's linear part is
    r² for resize·crop·flip·rotation) and its post-augmentation equivalent focal length in 704-wide pixels."""
    K = batch.intrinsics.double().numpy()  # [B, N, 3, 3]
    A = batch.img_aug.double().numpy()
    assert np.allclose(K[..., 0, 1], 0) and np.allclose(K[..., 2, :], [0, 0, 1])  # pinhole, no skew
    assert np.allclose(A[..., 2, :], [0, 0, 1])  # the camera's img_aug is affine (DPA's homography is in sensor2ego)
    r = np.sqrt(np.abs(np.linalg.det(A[..., :2, :2])))  # [B, N]
    _, w_in = builder.input_hw
    widths = np.array([[img.shape[2] for img in it["images"]] for it in items], dtype=np.float64)
    lo, hi = builder.resize_range  # multiplicative around W_in / W
    rel = r / (w_in / widths)
    assert np.all(rel >= lo - 1e-6) and np.all(rel <= hi + 1e-6)
    fx, fy = r * K[..., 0, 0], r * K[..., 1, 1]  # resized focal lengths, input pixels
    f_in = math.sqrt(2.0) / np.sqrt(1.0 / fx**2 + 1.0 / fy**2)  # square-pixel focal with the same pixel size (eq. 3)
    return r, f_in * PAPER_WIDTH / w_in


def test_idd_depth_scale_uses_the_resized_focal_length(setup):
    cfg, _, _, builder, items, batches = setup
    f_ref = cfg.idd.f_ref or DEFAULT_F_REF
    rs = []
    for _, batch in batches:
        r, f704 = _resize_and_focal(batch, builder, items)
        rs.append(r)
        assert batch.depth_scale is not None and batch.depth_scale.shape == r.shape
        np.testing.assert_allclose(batch.depth_scale.double().numpy(), f704 / f_ref, rtol=1e-4)
    rs = np.concatenate(rs).ravel()
    assert rs.max() / rs.min() > 1.1  # the random resize really varies (the check is not at one fixed scale)


def test_difl_labels_are_classes_of_the_post_augmentation_focal(setup):
    _, _, hooks, builder, items, batches = setup
    thresholds = np.array(get_rig(SOURCE).training.difl_thresholds)  # the paper's (tests/test_rig_files.py)
    assert tuple(hooks.difl_thresholds) == tuple(thresholds)
    labels = []
    for _, batch in batches:
        _, f704 = _resize_and_focal(batch, builder, items)
        want = (f704.reshape(-1)[:, None] >= thresholds[None, :]).sum(1)  # #{k : t_k <= f}
        near = np.abs(f704.reshape(-1)[:, None] - thresholds[None, :]).min(1) < 1e-3  # float ties: not judged
        got = batch.domain_labels.numpy()
        assert got.shape == want.shape
        np.testing.assert_array_equal(got[~near], want[~near])
        labels.append(got)
    assert len(np.unique(np.concatenate(labels))) >= 3  # the classifier sees several pseudo-domains


def _project(P: np.ndarray, s2e: np.ndarray, pts: np.ndarray):
    """Ego points ``[M, 3]`` → pixels ``[M, 2]`` and camera depth ``[M]`` through ``P`` (3×3) and a camera → ego pose."""
    cam = (pts - s2e[:3, 3]) @ s2e[:3, :3]  # R^T (p - c)
    q = cam @ P.T
    return q[:, :2] / q[:, 2:3], cam[:, 2], q[:, 2]


def test_dpa_camera_given_to_the_network_sees_the_objects_where_the_warped_image_shows_them(setup):
    _, _, _, builder, items, batches = setup
    h_in, w_in = builder.input_hw
    applied = moved = checked = 0
    for host, batch in batches:
        B, N = batch.intrinsics.shape[:2]
        for b in range(B):
            # GT boxes back from the augmented ego frame: inverse of the batch's bev_aug
            m = batch.bev_aug[b].double().numpy()
            bottom_aug = batch.gt[b]["centers"].double().numpy()  # box bottom centres, augmented ego frame
            bottom_aug[:, 2] -= batch.gt[b]["sizes"].double().numpy()[:, 2] / 2
            pts = (bottom_aug - m[:3, 3]) @ np.linalg.inv(m[:3, :3]).T  # ego frame
            raw = items[b]["gt_centers"].copy()
            raw[:, 2] -= items[b]["gt_sizes"][:, 2] / 2
            np.testing.assert_allclose(pts, raw, atol=1e-4)  # the boxes were moved by bev_aug itself
            for n in range(N):
                cam0 = batch.meta[b]["cameras"][n]  # the original calibration
                warp = host.warp_mat[b, n]  # what the stored image was warped with
                dpa_on = not np.allclose(warp, host.img_aug[b, n], atol=1e-9)
                applied += dpa_on
                # where the object is on the warped image: original camera, then the full warp
                uv_img, z0, w0 = _project(warp @ cam0["intrinsics"], cam0["sensor2ego"], pts)
                # the camera the network lifts with
                P = batch.img_aug[b, n].double().numpy() @ batch.intrinsics[b, n].double().numpy()
                uv_net, z1, _ = _project(P, batch.sensor2ego[b, n].double().numpy(), pts)
                vis = (z0 > 0.5) & (z1 > 0.5) & (w0 > 0) & (uv_img[:, 0] >= 0) & (uv_img[:, 0] <= w_in - 1) \
                    & (uv_img[:, 1] >= 0) & (uv_img[:, 1] <= h_in - 1)
                if not vis.any():
                    continue
                checked += int(vis.sum())
                err = np.abs(uv_net[vis] - uv_img[vis]).max()
                assert err < 0.02, f"batch camera ({b}, {n}), DPA {'on' if dpa_on else 'off'}: off by {err:.3f} px"
                if dpa_on:  # the warp moved the objects: the unperturbed camera would miss them
                    uv_old, _, _ = _project(host.img_aug[b, n] @ cam0["intrinsics"], cam0["sensor2ego"], pts)
                    moved += np.abs(uv_old[vis] - uv_img[vis]).max() > 0.3
    assert applied >= 4 and moved >= 4 and checked >= 20, (applied, moved, checked)


def test_the_batch_vouches_for_its_cameras_so_the_detector_plans_without_reading_back(setup, monkeypatch):
    """What the preset feeds the network: every batch carries a host digest of its cameras (all augmentation on:
    its img_aug is affine), one per draw, and the detector's forward plans with it without a single host read
    (counted on the CPU; on CUDA each would be a sync before the image backbone is queued), into the same plan the
    device's comparison and check would have built."""
    from test_pool_plan_host_reads import counted

    cfg, dom, hooks, _, _, batches = setup
    digests = [b.camera_digest for _, b in batches]
    assert all(isinstance(d, bytes) for d in digests) and len(set(digests)) == len(digests)
    model = hooks.build_model(dom, cfg)
    batch = batches[0][1]
    fhw = (batch.images.shape[-2] // 16, batch.images.shape[-1] // 16)
    cams = (batch.intrinsics, batch.sensor2ego, batch.img_aug, batch.bev_aug, fhw, batch.depth_scale)
    monkeypatch.setenv("DGBEV_WARP_POOL_PLAN", "frustum")  # (the CUDA default for new cameras; no read of its own)
    with pytest.MonkeyPatch.context() as mp, counted(mp) as reads:
        plan = model.view_transform.plan(*cams, camera_digest=batch.camera_digest)
    assert reads.ops == []
    with pytest.MonkeyPatch.context() as mp, counted(mp) as reads:
        ref = type(model.view_transform)(model.view_transform.grid, hooks.depth_bins).plan(*cams)
    assert reads.ops.count("aten._local_scalar_dense.default") == 1  # without the digest: the device check
    assert torch.equal(plan._keys, ref._keys) and torch.equal(plan._cell_start, ref._cell_start)


def test_view_transform_receives_a_softmax_over_depth_bins(setup):
    cfg, dom, hooks, _, _, batches = setup
    torch.manual_seed(0)
    model = hooks.build_model(dom, cfg).eval()
    seen = {}

    def grab(module, args):  # the view transform's inputs, unchanged (a pre-hook that returns None)
        seen["depth"] = args[0]

    handle = model.view_transform.register_forward_pre_hook(grab)
    batch = batches[0][1]
    try:
        with torch.no_grad():
            out = model(batch.images[:1], batch.intrinsics[:1], batch.sensor2ego[:1], batch.img_aug[:1],
                        batch.bev_aug[:1], depth_scale=batch.depth_scale[:1])
    finally:
        handle.remove()
    depth = seen["depth"].double()
    lo, hi, step = hooks.depth_bins
    D = int(round((hi - lo) / step))
    N = batch.images.shape[1]
    fH, fW = batch.images.shape[-2] // 16, batch.images.shape[-1] // 16
    assert N > 1 and depth.shape == (1, N, D, fH, fW)
    assert bool((depth >= 0).all())
    torch.testing.assert_close(depth.sum(2), torch.ones(1, N, fH, fW, dtype=torch.float64), rtol=0, atol=1e-5)
    # and it is the distribution of the logits the depth loss trains (BEVDepth's softmax over bins, per cell)
    logits = out["depth_logits"].double()
    want = torch.exp(logits - logits.logsumexp(2, keepdim=True))
    torch.testing.assert_close(depth, want, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("field, name", [("K", "intrinsics"), ("s2e", "sensor2ego"), ("img_aug", "img_aug")])
def test_a_camera_that_is_not_finite_is_named_before_anything_is_uploaded(setup, field, name):
    """The depth targets' value checks run on the host's matrices (so the device reads nothing back): a NaN in one
    camera of a real batch is refused with the array, the sample and the camera named."""
    import dataclasses

    _, _, _, builder, _, batches = setup
    host = batches[0][0]
    bad = getattr(host, field).copy()
    bad[1, 2, 0, 0] = np.nan
    with pytest.raises(ValueError, match=rf"^{name} of sample 1, camera 2 must be finite"):
        builder.finish(dataclasses.replace(host, **{field: bad}), 16)
    builder.finish(host, 16)  # the unchanged batch still goes through



def test_the_batch_warps_each_camera_from_its_own_image_whatever_the_others_sizes(setup):
    """The batch warps every camera in one call over images packed to a common size (``pack_images``). Oracle: the
    same warp of each camera's own, unpadded image alone, normalised as the batch is; the packed host tensor holds
    each image at the top left and zero elsewhere. The items' images are cropped to sizes that differ in height, in
    width and in both, so every padding branch runs."""
    from dgbev_warp.ops.warp_perspective import warp_perspective
    from dgbev_warp.pipeline.batch import IMAGENET_MEAN, IMAGENET_STD

    cfg, dom, hooks, builder, items, _ = setup
    cropped = []
    for b, it in enumerate(items):
        imgs = []
        for n, img in enumerate(it["images"]):
            k = b * len(it["images"]) + n
            imgs.append(img[:, : img.shape[1] - (k % 3) * 5, : img.shape[2] - (k % 2) * 7].contiguous())
        cropped.append({**it, "images": imgs})
    imgs = [img for it in cropped for img in it["images"]]
    assert len({tuple(i.shape[1:]) for i in imgs}) == 6  # heights and widths both vary
    h_in, w_in = builder.input_hw
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1) * 255.0
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1) * 255.0
    for seed in SEEDS[:2]:
        host = builder.prepare(cropped, [np.random.default_rng([seed, i]) for i in range(len(cropped))])
        batch = builder.finish(host, 16)
        assert host.images.dtype == torch.uint8 and not host.images.is_pinned()  # (pinned only for CUDA batches)
        hmax, wmax = max(i.shape[1] for i in imgs), max(i.shape[2] for i in imgs)
        assert host.images.shape == (len(imgs), 3, hmax, wmax)  # the common size is the largest height and width
        for k, img in enumerate(imgs):
            h, w = img.shape[1:]
            assert torch.equal(host.images[k, :, :h, :w], img)
            assert not host.images[k, :, h:].any() and not host.images[k, :, :, w:].any()
            hom = torch.from_numpy(host.warp_mat.reshape(-1, 3, 3)[k]).float()[None]
            alone = warp_perspective(img[None], hom, (h_in, w_in), padding="zeros")[0]
            b, n = divmod(k, len(cropped[0]["images"]))
            torch.testing.assert_close(batch.images[b, n], (alone - mean) / std, rtol=0, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_cuda_batch_uploads_pinned_images_and_warps_them_as_the_cpu_batch_does(setup):
    """For a CUDA batch ``prepare`` packs the images into pinned host memory (one asynchronous upload in ``finish``);
    the images the network gets are the CPU batch's, up to the two devices' float rounding."""
    cfg, dom, hooks, builder, items, batches = setup
    cuda = torch.device("cuda")
    gpu_builder = BatchBuilder(cfg, get_rig(SOURCE), cuda, DGHooks(cfg, get_rig(SOURCE), cuda))
    for seed, (host_cpu, batch_cpu) in zip(SEEDS[:2], batches):
        host = gpu_builder.prepare(items, [np.random.default_rng([seed, i]) for i in range(len(items))])
        assert host.images.is_pinned() and torch.equal(host.images, host_cpu.images)
        batch = gpu_builder.finish(host, 16)
        assert batch.images.device.type == "cuda"
        # (the two devices' warps agree within 2e-5 of the 0..255 range, test_warp_perspective; ÷ (255 · std) here)
        torch.testing.assert_close(batch.images.cpu(), batch_cpu.images, rtol=0, atol=1e-3)
