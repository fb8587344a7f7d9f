"""What a run writes: attitude.csv, params.json and the CCSDS AEM, checked by structure and by readers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from smoother.outputs import (
    ATTITUDE_EXTRA,
    ATTITUDE_HEADER,
    aem_object_id,
    dumps_json,
    params_dict,
    read_aem_quaternions,
    read_attitude_csv,
    to_jsonable,
    write_aem,
    write_attitude_csv,
    write_params_json,
)
from smoother.results import Estimate, ParameterSeries

EPOCH = np.datetime64("2024-02-22T22:25:00", "ns")
CREATED = "2024-03-01T12:00:00Z"


def make_estimate(n: int = 120, flip_signs: bool = True, linear_dipole: bool = False) -> Estimate:
    rng = np.random.default_rng(11)
    t_s = np.arange(n) * 1.0
    # a slow rotation about a fixed axis: consecutive quaternions are close
    angle = 0.01 * t_s
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    q = np.column_stack([np.sin(angle / 2)[:, None] * axis, np.cos(angle / 2)])
    if flip_signs:
        q[::7] *= -1.0  # sign jumps a writer must remove
    cov = np.broadcast_to(np.diag([1e-8, 2e-8, 3e-8]), (n, 3, 3)).copy()
    dip = ParameterSeries(np.array([0.0]), np.array([[1e-3, -2e-3, 5e-4]]), np.full((1, 3), 1e-4))
    if linear_dipole:
        dip = ParameterSeries(np.array([0.0, 60.0]), np.array([[1e-3, 0, 0], [2e-3, 0, 0]]),
                              np.full((2, 3), 1e-4), constant=False)
    return Estimate(
        method="smoother", epoch0=EPOCH, t_s=t_s, q=q,
        omega_body_rad_s=np.tile(0.01 * axis, (n, 1)), cov_att_rad2=cov,
        sigma_omega_rad_s=np.full((n, 3), 1e-5), k=0.0431, sigma_k=np.float64(2e-5),
        bias_nT=ParameterSeries(np.array([0.0]), np.array([[120.0, -35.0, 8.0]]), np.full((1, 3), 1.5)),
        dipole_Am2=dip, residual=rng.normal(0.0, 1.0, n), sigma_meas=1.0,
        status="Solve_Succeeded", success=np.bool_(True),
        stats={"iterations": np.int64(17), "time_s": {"build": np.float32(1.25), "solve": 2.0},
               "chi2_per_reading": np.float64(1.02), "history": np.array([3.0, 2.0]), "bad": float("nan")},
    )


# --------------------------------------------------------------------------- attitude.csv

def test_attitude_csv_columns_and_round_trip(tmp_path):
    est = make_estimate()
    p = write_attitude_csv(tmp_path / "attitude.csv", est)
    lines = p.read_text().splitlines()
    assert lines[0] == ",".join(ATTITUDE_HEADER + ATTITUDE_EXTRA)
    assert lines[0].startswith("time_utc,q1,q2,q3,q0,wx_dps,wy_dps,wz_dps,sigma_att_deg")
    assert len(lines) == 1 + len(est.t_s)
    assert lines[1].startswith("2024-02-22T22:25:00.000Z,")
    back = read_attitude_csv(p)
    assert back.epoch0 == EPOCH
    np.testing.assert_array_equal(back.t_s, est.t_s)
    # the sign is continuous and the rotation unchanged
    assert np.all(np.sum(back.q[1:] * back.q[:-1], axis=1) > 0)
    np.testing.assert_allclose(np.abs(np.sum(back.q * est.q, axis=1)), 1.0, atol=1e-11)
    np.testing.assert_allclose(back.omega_body_rad_s, est.omega_body_rad_s, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(back.sigma_att_deg, np.rad2deg(np.sqrt(6e-8)), rtol=1e-5)
    np.testing.assert_allclose(back.sigma_omega_rad_s, 1e-5, rtol=1e-5)
    np.testing.assert_allclose(back.residual, est.residual, rtol=1e-5, atol=1e-6)


def test_attitude_csv_without_extra_columns(tmp_path):
    p = write_attitude_csv(tmp_path / "a.csv", make_estimate(5), extra=False)
    assert p.read_text().splitlines()[0] == ",".join(ATTITUDE_HEADER)
    back = read_attitude_csv(p)
    assert back.sigma_omega_rad_s is None and back.residual is None


# --------------------------------------------------------------------------- params.json

def test_params_json_keys_order_and_values(tmp_path):
    est = make_estimate()
    p = write_params_json(tmp_path / "params.json", est, extra={"case": "demo"})
    data = json.loads(p.read_text())
    assert list(data) == ["method", "epoch0_utc", "k", "sigma_k", "bias_nT", "sigma_bias_nT", "dipole_Am2",
                          "sigma_dipole_Am2", "residual_rms", "residual_rms_nT", "sigma_meas", "n_readings",
                          "status", "success", "stats", "residual_rms_inliers", "n_residual_outliers", "case"]
    assert data["k"] == 0.0431 and data["sigma_k"] == 2e-5
    assert data["bias_nT"] == [120.0, -35.0, 8.0] and data["sigma_bias_nT"] == [1.5, 1.5, 1.5]
    assert data["dipole_Am2"] == [1e-3, -2e-3, 5e-4]
    assert data["residual_rms"] == pytest.approx(est.residual_rms)
    assert data["residual_rms_nT"] == pytest.approx(est.residual_rms / 0.0431)
    assert data["success"] is True and data["status"] == "Solve_Succeeded"
    assert data["stats"] == {"iterations": 17, "time_s": {"build": 1.25, "solve": 2.0},
                             "chi2_per_reading": 1.02, "history": [3.0, 2.0], "bad": None}
    assert "NaN" not in p.read_text()
    assert p.read_text() == write_params_json(tmp_path / "again.json", est, {"case": "demo"}).read_text()


def test_params_json_gives_the_residual_rms_without_the_wild_readings():
    est = make_estimate()
    clean = est.residual.copy()
    est.residual[[3, 7]] = [300.0, -80.0]            # two readings far beyond 5 sigma
    data = params_dict(est)
    assert data["residual_rms"] > 10.0 * data["residual_rms_inliers"]
    assert data["n_residual_outliers"] == 2
    assert data["residual_rms_inliers"] == pytest.approx(np.sqrt(np.mean(np.delete(clean, [3, 7]) ** 2)))


def test_params_json_time_series(tmp_path):
    data = params_dict(make_estimate(linear_dipole=True))
    assert data["dipole_Am2"] == {"t_utc": ["2024-02-22T22:25:00.000Z", "2024-02-22T22:26:00.000Z"],
                                  "t_s": [0.0, 60.0], "value": [[1e-3, 0.0, 0.0], [2e-3, 0.0, 0.0]]}
    assert data["sigma_dipole_Am2"]["value"] == [[1e-4] * 3] * 2
    assert json.loads(dumps_json(data)) == data


def test_to_jsonable():
    assert to_jsonable({1: np.arange(2), "t": EPOCH, "x": (np.float32(0.5), np.inf)}) == \
        {"1": [0, 1], "t": "2024-02-22T22:25:00.000Z", "x": [0.5, None]}


# --------------------------------------------------------------------------- CCSDS AEM

def aem_text(tmp_path, est=None, **kw):
    est = est or make_estimate()
    p = write_aem(tmp_path / "attitude.aem", est, "AVION", "2023-001A", creation_date=CREATED, **kw)
    return p, p.read_text()


def test_aem_structure(tmp_path):
    est = make_estimate()
    p, text = aem_text(tmp_path, est, comments=["case demo"])
    lines = text.splitlines()
    assert lines[0] == "CCSDS_AEM_VERS = 2.0"
    assert lines[1] == "CREATION_DATE = 2024-03-01T12:00:00.000"
    assert lines[2] == "ORIGINATOR = smoother"
    meta = lines[lines.index("META_START") + 1:lines.index("META_STOP")]
    kv = dict(s.split(" = ", 1) for s in meta if not s.startswith("COMMENT"))
    assert list(kv) == ["OBJECT_NAME", "OBJECT_ID", "REF_FRAME_A", "REF_FRAME_B", "TIME_SYSTEM",
                        "START_TIME", "STOP_TIME", "ATTITUDE_TYPE"]
    assert kv["REF_FRAME_A"] == "GCRF" and kv["REF_FRAME_B"] == "SC_BODY_1"
    assert kv["TIME_SYSTEM"] == "UTC" and kv["ATTITUDE_TYPE"] == "QUATERNION"
    assert kv["START_TIME"] == "2024-02-22T22:25:00.000" and kv["STOP_TIME"] == "2024-02-22T22:26:59.000"
    comments = " ".join(s for s in meta if s.startswith("COMMENT"))
    assert "v_body = A(q) v_gcrf" in comments and "Q1 Q2 Q3 QC" in comments and "case demo" in comments
    assert "QUATERNION_TYPE" not in text  # v2: always scalar last
    data = lines[lines.index("DATA_START") + 1:lines.index("DATA_STOP")]
    assert len(data) == len(est.t_s) and lines[-1] == "DATA_STOP"
    fields = data[3].split()
    assert fields[0] == "2024-02-22T22:25:03.000" and len(fields) == 5
    t, q = read_aem_quaternions(p)
    assert t[0] == EPOCH
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-11)
    assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)
    np.testing.assert_allclose(np.abs(np.sum(q * est.q, axis=1)), 1.0, atol=1e-11)


def test_aem_creation_date_is_reproducible(tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1709294400")  # 2024-03-01T12:00:00Z
    est = make_estimate(10)
    a = write_aem(tmp_path / "a.aem", est, "AVION", "2023-001A").read_text()
    assert "CREATION_DATE = 2024-03-01T12:00:00.000" in a
    b = write_aem(tmp_path / "b.aem", est, "AVION", "2023-001A").read_text()
    assert a == b


def test_aem_read_by_an_independent_parser(tmp_path):
    ccsds_ndm = pytest.importorskip("ccsds_ndm")  # ccsds-ndm-py (MPL-2.0)
    est = make_estimate()
    p, _ = aem_text(tmp_path, est)
    aem = ccsds_ndm.Aem.from_file(str(p))
    assert aem.validate() in (None, [])
    assert aem.header.originator == "smoother"
    seg = aem.segments[0]
    m = seg.metadata
    assert (m.object_name, m.object_id, m.ref_frame_a, m.ref_frame_b) == ("AVION", "2023-001A", "GCRF", "SC_BODY_1")
    assert str(m.time_system).endswith("UTC") and str(m.attitude_type).endswith("QUATERNION")
    q = np.asarray(seg.data.attitude_states_numpy)
    assert q.shape == (len(est.t_s), 4)
    _, ours = read_aem_quaternions(p)
    np.testing.assert_allclose(q, ours, rtol=0, atol=1e-12)
    assert seg.data.attitude_states_epochs[0].startswith("2024-02-22T22:25:00")


def test_aem_object_id():
    assert aem_object_id("1 99999U 23001A   24053.50000000  .00000000  00000-0  28000-3 0  9993") == "2023-001A"
    assert aem_object_id("1 25544U 98067A   08264.51782528 -.00002182  00000-0 -11606-4 0  2927") == "1998-067A"
    assert aem_object_id("1 99999U          24053.50000000  .00000000  00000-0  28000-3 0  9993") == "99999"


def test_writes_leave_no_temporary_files(tmp_path):
    est = make_estimate(5)
    write_attitude_csv(tmp_path / "attitude.csv", est)
    write_params_json(tmp_path / "params.json", est)
    write_aem(tmp_path / "attitude.aem", est, "A", "B", creation_date=CREATED)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["attitude.aem", "attitude.csv", "params.json"]
