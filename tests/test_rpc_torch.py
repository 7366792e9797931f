"""The torch RPC twin agrees with the numpy RPCModel to 1e-9 px, batched, on any device."""

import numpy as np
import pytest
import torch

from satpipe.errors import InputError
from satpipe.geometry.rpc import read_rpc
from satpipe.geometry.rpc_torch import TorchRPC
from tests.mvs_testkit import make_rpc


def _models():
    return [make_rpc(512, 2.5, tilt_row_deg=-22, nonlinear=2e-3),
            make_rpc(512, 2.5, tilt_row_deg=22, rotation_deg=8, shift=(30, -12))]


def test_projection_matches_numpy():
    models = _models()
    trpc = TorchRPC.from_models(models)
    rng = np.random.default_rng(0)
    lon = 100.0 + rng.uniform(-0.005, 0.005, (2, 3000))
    lat = 30.0 + rng.uniform(-0.005, 0.005, (2, 3000))
    alt = rng.uniform(600, 1400, (2, 3000))
    col, row = trpc.projection(torch.tensor(lon), torch.tensor(lat), torch.tensor(alt))
    assert col.dtype == torch.float64 and col.shape == (2, 3000)
    for b, m in enumerate(models):
        c, r = m.projection(lon[b], lat[b], alt[b])
        assert np.abs(col[b].numpy() - c).max() < 1e-9
        assert np.abs(row[b].numpy() - r).max() < 1e-9


def test_localization_round_trip_below_1e_9_px():
    models = _models()
    trpc = TorchRPC.from_models([m.to_dict() for m in models])
    rng = np.random.default_rng(1)
    col = torch.tensor(rng.uniform(-20, 530, (2, 40, 50)))
    row = torch.tensor(rng.uniform(-20, 530, (2, 40, 50)))
    alt = torch.tensor(rng.uniform(600, 1400, (2, 40, 50)))
    lon, lat = trpc.localization(col, row, alt)
    assert lon.shape == (2, 40, 50)
    for b, m in enumerate(models):
        c, r = m.projection(lon[b].numpy(), lat[b].numpy(), alt[b].numpy())
        assert np.abs(c - col[b].numpy()).max() < 1e-9
        assert np.abs(r - row[b].numpy()).max() < 1e-9
        lon_np, lat_np = m.localization(col[b].numpy(), row[b].numpy(), alt[b].numpy())
        assert np.abs(lon_np - lon[b].numpy()).max() < 1e-11


def test_crop_and_scale_follow_numpy():
    m = _models()[1]
    trpc = TorchRPC.from_models(m)
    f64 = dict(dtype=torch.float64)
    lon, lat, alt = torch.tensor([[100.001]], **f64), torch.tensor([[29.999]], **f64), torch.tensor([[900.0]], **f64)
    for tm, nm in [(trpc.cropped(17.0, 40.0), m.cropped(17.0, 40.0)), (trpc.scaled(4), m.scaled(4))]:
        c, r = tm.projection(lon, lat, alt)
        cn, rn = nm.projection(100.001, 29.999, 900.0)
        assert abs(c.item() - cn) < 1e-9 and abs(r.item() - rn) < 1e-9


def test_single_camera_accepts_unbatched_points_and_refuses_float32():
    m = _models()[0]
    trpc = TorchRPC.from_models(m)
    lon, lat = trpc.localization([10.0, 200.0], [5.0, 300.0], 1000.0)
    assert lon.shape == (1, 2)
    with pytest.raises(InputError, match="float64"):
        trpc.projection(torch.tensor([100.0]), torch.tensor([30.0]), torch.tensor([1000.0]))


def test_shared_pleiades_crop(triplet):
    """Normalised image coordinates far outside [-1, 1] (the shared crops) still converge."""
    m = read_rpc(triplet[1])
    trpc = TorchRPC.from_models(m)
    col, row = np.meshgrid(np.linspace(0, 1023, 30), np.linspace(0, 1029, 30))
    alt = np.random.default_rng(2).uniform(80, 280, col.shape)
    lon, lat = trpc.localization(torch.tensor(col)[None], torch.tensor(row)[None], torch.tensor(alt)[None])
    c, r = m.projection(lon[0].numpy(), lat[0].numpy(), alt)
    assert np.abs(c - col).max() < 1e-9 and np.abs(r - row).max() < 1e-9


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    trpc = TorchRPC.from_models(_models())
    col = torch.rand(2, 1000, dtype=torch.float64) * 500
    row = torch.rand(2, 1000, dtype=torch.float64) * 500
    alt = torch.full((2, 1000), 1000.0, dtype=torch.float64)
    lon_c, lat_c = trpc.localization(col, row, alt)
    lon_g, lat_g = trpc.to("cuda").localization(col.cuda(), row.cuda(), alt.cuda())
    assert (lon_g.cpu() - lon_c).abs().max() < 1e-12


def test_seed_fit_is_full_rank_at_one_height(monkeypatch):
    """CUDA's least squares (QR) assumes full rank: a query at one height must not make the fit singular."""
    import satpipe.geometry.rpc_torch as rpc_torch

    real = torch.linalg.lstsq
    ranks = []

    def checked(A, B, **kw):
        ranks.append(int(torch.linalg.matrix_rank(A).min()))
        return real(A, B, **kw)

    monkeypatch.setattr(rpc_torch.torch.linalg, "lstsq", checked)
    trpc = TorchRPC.from_models(_models())
    rng = np.random.default_rng(3)
    col = torch.tensor(rng.uniform(0, 500, (2, 500)))
    row = torch.tensor(rng.uniform(0, 500, (2, 500)))
    alt = torch.full((2, 500), 1000.0, dtype=torch.float64)
    lon, lat = trpc.localization(col, row, alt)
    assert ranks and min(ranks) == 4
    for b, m in enumerate(_models()):
        c, r = m.projection(lon[b].numpy(), lat[b].numpy(), alt[b].numpy())
        assert np.abs(c - col[b].numpy()).max() < 1e-9 and np.abs(r - row[b].numpy()).max() < 1e-9
