"""dataset: loader shapes, mu_h alignment and end-of-episode repeats, sharding, seeding."""

import json
import os
import shutil
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from mw_jax import datagen, masks
from mw_jax.dataset import DatasetError, MetaWorldDataset, make_loader

from test_datagen import tiny_dataset_config  # noqa: E402  (tests/ is on sys.path under pytest)


def _prompt_fn(cfg):
    try:
        from mw_jax.prompt import PromptBuilder

        return PromptBuilder(cfg).encode
    except Exception:  # noqa: BLE001 - fall back to a trivial tokenizer
        def enc(s):
            ids = np.array([len(w) for w in s.split()][: cfg.data.max_text_tokens], np.int32)
            return ids, np.ones(len(ids), bool)
        return enc


@pytest.fixture(scope="module")
def tiny():
    cfg = tiny_dataset_config()
    datagen.generate(cfg, progress=False)
    return cfg, MetaWorldDataset(cfg.data.path)


def test_errors_name_the_path(tmp_path, tiny):
    with pytest.raises(DatasetError, match=str(tmp_path / "nope")):
        MetaWorldDataset(tmp_path / "nope")
    cfg, _ = tiny
    part = tmp_path / "partial"
    shutil.copytree(cfg.data.path, part)
    m = json.loads((part / "manifest.json").read_text())
    (part / "manifest.json").write_text(json.dumps({**m, "complete": False}))
    with pytest.raises(DatasetError, match="partial"):
        MetaWorldDataset(part)
    (part / "manifest.json").write_text(json.dumps(m))
    e = m["episodes"][0]
    os.remove(part / "episodes" / e["task"] / str(e["seed"]) / "masks.npy")
    with pytest.raises(DatasetError, match="masks.npy"):
        MetaWorldDataset(part)


def test_batch_shapes_and_targets(tiny):
    cfg, ds = tiny
    B, H, Hq, G = 8, cfg.model.action_horizon, cfg.model.aimg.num_queries, cfg.model.visual_grid
    it = make_loader(ds, cfg, B, seed=0, prompt_fn=_prompt_fn(cfg), with_index=True)
    seen_end = False
    for _ in range(12):
        b = next(it)
        S = cfg.data.image_size
        assert b["image"].shape == (B, S, S, 3) and b["image"].dtype == np.uint8
        assert b["tokens"].dtype == np.int32 and b["token_mask"].dtype == bool
        assert b["tokens"].shape == b["token_mask"].shape and b["tokens"].shape[0] == B
        assert b["proprio"].shape == (B, cfg.model.proprio_dim) and b["proprio"].dtype == np.float32
        assert b["actions"].shape == (B, H, 4) and b["actions"].dtype == np.float32
        assert b["motion_target"].shape == (B, Hq, G * G) and b["motion_target"].dtype == np.float32
        np.testing.assert_allclose(b["motion_target"].sum(-1), 1.0, rtol=1e-5)
        for i in range(B):
            ep, t = int(b["episode"][i]), int(b["t"][i])
            arr = ds.arrays(ep)
            T = len(arr["actions"])
            np.testing.assert_array_equal(b["image"][i], ds.image(ep, t))
            st = ds.norm_stats_for(False)
            np.testing.assert_allclose(b["proprio"][i], (arr["proprio"][t, :4] - st["mean"]) / st["std"], rtol=1e-5)
            for h in range(H):
                np.testing.assert_array_equal(b["actions"][i, h], arr["actions"][min(t + h, T - 1)])
            for h in range(Hq):
                frame = min(t + 1 + h, T)  # frame t+h+1, the last frame repeated past the end
                mu = masks.motion_targets(masks.area_fractions(ds.mask(ep, frame), G), cfg.loss.mask_epsilon)
                np.testing.assert_allclose(b["motion_target"][i, h], mu, rtol=1e-6)
            if t + H > T:
                seen_end = True
                np.testing.assert_array_equal(b["actions"][i, -1], arr["actions"][-1])
                np.testing.assert_array_equal(b["motion_target"][i, -1], b["motion_target"][i, -2])
    assert seen_end


def test_proprio_normalised(tiny):
    cfg, ds = tiny
    it = make_loader(ds, cfg, len(ds), seed=1, prompt_fn=_prompt_fn(cfg), prefetch=0)
    p = next(it)["proprio"]
    # one epoch = every training frame once; stats are over exactly those frames
    np.testing.assert_allclose(p.mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(p.std(0), 1, atol=1e-3)


def test_shards_disjoint_and_seeded(tiny):
    cfg, ds = tiny
    n = len(ds)
    fn = _prompt_fn(cfg)

    def idx(seed, si, sc, count, batch=1, start_step=0):
        it = make_loader(ds, cfg, batch, seed=seed, prompt_fn=fn, shard_index=si, shard_count=sc,
                         with_index=True, prefetch=2, start_step=start_step)
        out = []
        for _ in range(count):
            b = next(it)
            out.append(list(zip(b["episode"].tolist(), b["t"].tolist())))
        return out

    a = idx(0, 0, 2, n // 2)
    b = idx(0, 1, 2, n // 2)
    assert not {x for r in a for x in r} & {x for r in b for x in r}
    assert len({x for r in a + b for x in r}) == 2 * (n // 2)
    assert idx(0, 0, 2, n // 2) == a  # same seed, same order
    assert idx(5, 0, 2, n // 2) != a
    full = idx(3, 0, 1, n)
    assert len({x for r in full for x in r}) == n  # one epoch visits every sample once
    # the global batches do not depend on the host count: 3 hosts' rows, stacked in host
    # order, are one host's batch of the global size, across an epoch boundary and resumed
    steps = n // 6 + 2
    whole = idx(7, 0, 1, steps, batch=6)
    hosts = [idx(7, i, 3, steps, batch=2) for i in range(3)]
    assert [sum((h[k] for h in hosts), []) for k in range(steps)] == whole
    assert sum((idx(7, i, 3, 1, batch=2, start_step=steps - 1)[0] for i in range(3)), []) == whole[-1]
    # start_step resumes the same stream (across an epoch boundary, too)
    it = make_loader(ds, cfg, 3, seed=0, prompt_fn=fn, with_index=True, prefetch=0)
    seq = [next(it) for _ in range(n // 3 + 3)]
    k = n // 3 + 1
    res = next(make_loader(ds, cfg, 3, seed=0, prompt_fn=fn, with_index=True, prefetch=0, start_step=k))
    np.testing.assert_array_equal(res["episode"], seq[k]["episode"])
    np.testing.assert_array_equal(res["t"], seq[k]["t"])


def test_throughput(tiny):
    cfg, ds = tiny
    it = make_loader(ds, cfg, 16, seed=0, prompt_fn=_prompt_fn(cfg))
    next(it)
    t = time.perf_counter()
    for _ in range(20):
        next(it)
    sps = 20 * 16 / (time.perf_counter() - t)
    print(f"\nloader: {sps:.0f} samples/s (tiny, 56 px, batch 16)")
    assert sps > 100
