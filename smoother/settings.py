"""Estimator settings: frozen dataclasses read from the tables of a case file.

Each table of ``case.toml`` named in `TABLES` maps onto one dataclass; every
field has a documented default and unit (``metadata['doc']``), so a case with
only the keys of interface.md runs.  `case.settings_from_table` validates a
table against its dataclass (unknown keys with a suggestion, wrong types).
Defaults were chosen by measurement; see docs/design/.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields


def _f(default, doc: str, choices: tuple | None = None, minimum: float | None = None,
       exclusive_minimum: bool = False):
    return field(default=default, metadata={"doc": doc, "choices": choices, "minimum": minimum,
                                            "exclusive_minimum": exclusive_minimum})


@dataclass(frozen=True)
class SmootherSettings:
    """Table ``[smoother]``: the multiple-shooting batch smoother of one arc."""

    shooting_interval_s: float = _f(20.0, "spacing of the shooting nodes, s", minimum=0.0, exclusive_minimum=True)
    max_step_s: float = _f(20.0, "longest RK4 step inside a shooting interval, s (the readings are read off the "
                           "steps by Hermite interpolation)", minimum=0.0, exclusive_minimum=True)
    max_step_deg: float = _f(10.0, "largest rotation per RK4 step at the fastest rate of the initial guess's "
                             "trajectory, deg (the step is the shorter of this and max_step_s; see "
                             "docs/design/smoother.md)", minimum=0.0, exclusive_minimum=True)
    dipole: str = _f("auto", "residual dipole model: none, constant, linear (piecewise linear in time, a random "
                     "walk between knots) or auto (linear when the arc holds two knot spacings, else constant)",
                     choices=("auto", "none", "constant", "linear"))
    dipole_knot_s: float = _f(60.0, "spacing of the dipole knots when dipole = linear, s", minimum=0.0,
                              exclusive_minimum=True)
    sigma_dipole_Am2: float = _f(3e-4, "dipole random-walk density, A m^2 / sqrt(s): the prior 1-sigma change "
                                 "between knots is this times sqrt(spacing) (same meaning and default as [ekf])",
                                 minimum=0.0, exclusive_minimum=True)
    bias: str = _f("linear", "bias model: constant or linear (piecewise linear, a random walk between knots; "
                   "constant on arcs shorter than two knot spacings)", choices=("constant", "linear"))
    bias_knot_s: float = _f(60.0, "spacing of the bias knots when bias = linear, s", minimum=0.0,
                            exclusive_minimum=True)
    sigma_bias_nT: float = _f(5.0, "bias random-walk density, nT / sqrt(s) (same meaning and default as [ekf])",
                              minimum=0.0, exclusive_minimum=True)
    bias_process: str = _f("integrated", "the bias knots' prior: walk (a random walk of density sigma_bias_nT, the "
                           "published filter's) or integrated (an integrated random walk of density "
                           "sigma_bias_accel_nT: a prior on the drift's curvature, its first slope with the walk's "
                           "prior; a thermal drift is smooth.  docs/design/smoother.md)",
                           choices=("walk", "integrated"))
    sigma_bias_accel_nT: float = _f(0.05, "density of the noise driving the bias's rate when bias_process = "
                                    "integrated, nT / s^1.5: the prior 1-sigma change of slope at a knot is this "
                                    "times sqrt(2 spacing / 3)", minimum=0.0, exclusive_minimum=True)
    sigma_torque_Nm: float = _f(2e-7, "disturbance-torque white-noise density, N m / sqrt(Hz): each shooting "
                                "interval gets a constant torque of prior 1-sigma density / sqrt(interval); "
                                "0 switches it off.  2e-7: the low-frequency density sigma sqrt(2 tau) of a "
                                "~1e-8 N m aerodynamic plus radiation torque correlated over ~200 s "
                                "(docs/design/smoother.md)", minimum=0.0)
    panels: str = _f("auto", "face dipoles: on adds a dipole per sunlit solar-panel face, d_f max(0, n_f . s_body) "
                     "(1 - eclipse), constant over the arc and estimated with the rest, and slows the dipole's "
                     "walk to the panels densities (the MAP of the [ekf] panels model); auto lets the filter bank's "
                     "innovation likelihood choose between that and the walk model over the arc (windowed runs: "
                     "over the first window, for all; the default, see docs/design/smoother.md); off: the walk "
                     "model", choices=("off", "on", "auto"))
    panel_normals_body: tuple[tuple[float, float, float], ...] = _f(
        ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),
        "outward normals of the faces whose solar-cell currents make a dipole (panels = on), body axes; "
        "default: [spacecraft] panel_normals_body when the case gives it, else the six faces")
    sigma_panel_Am2: float = _f(0.01, "prior 1-sigma of each component of each face's dipole at normal incidence, "
                                "A m^2 (same meaning and default as [ekf])", minimum=0.0, exclusive_minimum=True)
    panels_sigma_dipole_Am2: float = _f(3e-5, "dipole random-walk density when panels = on (the faces carry the "
                                        "fast part), A m^2 / sqrt(s) (same meaning and default as [ekf])",
                                        minimum=0.0, exclusive_minimum=True)
    panels_sigma_dipole_accel: float = _f(3e-6, "when panels = on, density of the noise driving the dipole's rate "
                                          "(an integrated random walk on top of the walk), A m^2 / s^1.5: the prior "
                                          "is then on each change of the piecewise-linear dipole's slope at a knot "
                                          "(1-sigma from both densities); 0: the walk alone (same meaning and "
                                          "default as [ekf])", minimum=0.0)
    field_error_nT: float = _f(30.0, "RMS magnitude of the field the IGRF misses (crust beyond degree 13, external "
                               "fields), nT: estimated with the rest as a Gauss-Markov vector in GCRF, piecewise "
                               "linear between knots (same meaning as [ekf]); 0 trusts the IGRF exactly.  The "
                               "default is the order of the IGRF's errors in low orbit in quiet conditions "
                               "(docs/design/smoother.md has the reasoning and the measurements)", minimum=0.0)
    field_error_correlation_s: float = _f(300.0, "correlation time of that field along the orbit, s", minimum=0.0,
                                          exclusive_minimum=True)
    field_error_knot_s: float = _f(60.0, "spacing of the field-error knots, s", minimum=0.0, exclusive_minimum=True)
    adapt_field_error: bool = _f(True, "when one EM step from the answer (a windowed run's: from its first window) "
                                 "puts the field error's RMS above 1.2 field_error_nT (the readings resolve a "
                                 "larger field than the prior's), re-solve once with the level raised to it (at "
                                 "most 3x; a windowed run keeps it for every window): accuracy and honest sigma on "
                                 "fast rotators under a disturbed field (docs/design/smoother.md, windows.md)")
    sensing: str = _f("auto", "the sensing axes beyond one k: auto (after the answer, where a score test of the "
                      "readings asks for it, fit the eight free entries of a sensing matrix T, T_xx = 1: per-axis "
                      "gains and tilted, non-orthogonal axes; re-solve with it; a windowed run calibrates on its "
                      "first window) or off (the interface's one-k model only); docs/design/smoother.md",
                      choices=("auto", "off"))
    adapt_torque: bool = _f(True, "after the answer (a windowed run's: its first window), re-solve it with the "
                            "process torque's density raised by sqrt(10), 10 and 10^1.5 in turn, each kept while "
                            "the readings' Laplace evidence rises by at least 10 (a windowed run keeps the density "
                            "for every window): accuracy and honest sigma under a disturbance torque larger than "
                            "sigma_torque_Nm holds (docs/design/smoother.md)")
    rigid_check: bool = _f(True, "after the solve, refit with the rigid model (constant bias, no process torque, "
                           "dipole knots every rigid_dipole_knot_s) and keep it when its robust chi2/n is "
                           "consistent with white noise (within 4 sqrt(2/n) of 1) and Akaike's criterion (robust "
                           "chi2 + 2 effective parameters) does not prefer the flexible fit: the readings then hold "
                           "nothing the random walks must explain")
    rigid_stage_s: float = _f(960.0, "continuation stages up to this length fit the rigid model; longer ones "
                              "go on with it while its fit stays white noise (robust chi2/n within 4 sqrt(2/n) of "
                              "1, with rigid_check on), else the random walks (intermediate stages are abandoned "
                              "above robust chi2/n 10, the final fit judged by chi2_accept), s", minimum=0.0)
    rigid_dipole_knot_s: float = _f(300.0, "dipole knot spacing of the rigid model, s", minimum=0.0,
                                    exclusive_minimum=True)
    residual_correlation_s: float = _f(100.0, "reported covariances widened for residuals correlated up to "
                                       "this lag, s (a Newey-West sandwich; 0: the model's covariance, which "
                                       "takes the readings' errors for white noise).  Single arcs; the search, "
                                       "its checks and the windows use the model's (docs/design/smoother.md)",
                                       minimum=0.0)
    robust: str = _f("huber", "loss on normalised residuals: l2 or huber", choices=("l2", "huber"))
    huber_threshold: float = _f(3.0, "Huber threshold in units of the noise sigma", minimum=0.0,
                                exclusive_minimum=True)
    hessian: str = _f("gauss-newton", "IPOPT Hessian: gauss-newton or exact (the Hessian of the Lagrangian, with "
                      "robust = huber the kernel's curvature taken as IRLS's weight; docs/design/smoother.md: "
                      "for measurement)", choices=("gauss-newton", "exact"))
    max_iter: int = _f(200, "IPOPT iteration limit of the final solve", minimum=1)
    stage_max_iter: int = _f(60, "IPOPT iteration limit of the intermediate continuation stages", minimum=1)
    chi2_accept: float = _f(2.0, "largest accepted robust chi-square per reading before re-seeding; with the "
                            "random walks the right basin fits to the noise (measured 0.9-1.05, the flare case's "
                            "defects included) and wrong ones do not (3-25; one at 2.98 was 98 deg off); a case's "
                            "sigma more than 1.3x below the readings' own scatter is replaced by it (arc.checked_sigma"
                            "); one 10-30 % too small may need this raised", minimum=0.0,
                            exclusive_minimum=True)
    second_opinions: bool = _f(True, "when an accepted answer of an arc of 20 min or more is weakly determined "
                               "(over 10 % of its readings with a 1-sigma above 1 deg about their weakest axis) "
                               "or came after starts that led nowhere, solve the arc again from the answer's start "
                               "turned 90, 180 and 270 deg about the body-frame field: a better fit replaces the "
                               "answer, a white one far from it makes the status say ambiguous")
    max_reseeds: int = _f(8, "re-seeds tried when a solve is not accepted (an abandoned candidate costs one "
                          "short stage)", minimum=0)


@dataclass(frozen=True)
class SeedSettings:
    """Table ``[seed]``: the differential-evolution global search that seeds the smoother."""

    subarc_s: float = _f(120.0, "length of the first sub-arc, searched by DE over attitude and rate, s",
                         minimum=0.0, exclusive_minimum=True)
    max_rate_deg_s: float = _f(5.0, "bound on each rate component searched, deg/s (two searches within it on "
                               "every arc, their own random streams, the better fit kept); where nothing within "
                               "it fits the sub-arc (the best beyond 4 sigma RMS) the search is made again with "
                               "other random streams (4 searches in all), then with it doubled, up to twice (a "
                               "faster tumble)", minimum=0.0, exclusive_minimum=True)
    max_dipole_Am2: float = _f(0.2, "bound on each dipole component searched, A m^2 (0: no dipole)", minimum=0.0)
    population: int = _f(240, "DE population size (all evaluated at once)", minimum=10)
    generations: int = _f(60, "DE generation limit", minimum=1)
    candidates: int = _f(24, "best distinct DE candidates carried into the polish", minimum=1)
    seed: int = _f(1, "random seed of the search (deterministic)")
    step_s: float = _f(2.0, "integration step of the search's propagation, s", minimum=0.0,
                       exclusive_minimum=True)


@dataclass(frozen=True)
class EkfSettings:
    """Table ``[ekf]``: the extended Kalman filter (state q, ω, m_res, ΔB; docs/design/ekf.md)."""

    init: str = _f("seed", "initialisation: seed (the DE search) or blind (no seed: the bank of blind starts)",
                   choices=("seed", "blind"))
    scale: str = _f("calibration", "where k comes from: calibration (attitude-independent) or smoother",
                    choices=("calibration", "smoother"))
    sigma_torque_Nm: float = _f(1e-7, "disturbance-torque noise density, N m / sqrt(Hz)", minimum=0.0)
    sigma_dipole_Am2: float = _f(3e-4, "dipole random-walk density of the walk model, A m^2 / sqrt(s)", minimum=0.0)
    sigma_bias_nT: float = _f(5.0, "bias random-walk density, nT / sqrt(s)", minimum=0.0)
    max_step_s: float = _f(1.0, "longest prediction step, s", minimum=0.0, exclusive_minimum=True)
    field_error_nT: float = _f(0.0, "RMS magnitude of the field the IGRF misses (crust beyond degree 13, external "
                               "fields), nT; > 0 adds it to the state as a Gauss-Markov vector in GCRF",
                               minimum=0.0)
    field_error_correlation_s: float = _f(300.0, "correlation time of that field along the orbit, s", minimum=0.0,
                                          exclusive_minimum=True)
    dipole_model: str = _f("auto", "process model: walk (random-walk dipole and bias, the published filter), quiet "
                           "(the same, every density times quiet_factor), panels (plus a dipole per sunlit face "
                           "proportional to the cosine of the Sun's incidence, and a smoothly drifting rest) or "
                           "auto (all three run over the whole arc, the likeliest kept)",
                           choices=("walk", "quiet", "panels", "auto"))
    quiet_factor: float = _f(0.3, "the quiet model's densities relative to the walk model's", minimum=0.0,
                             exclusive_minimum=True)
    panel_normals_body: tuple[tuple[float, float, float], ...] = _f(
        ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),
        "outward normals of the faces whose solar-cell currents make a dipole (panels model), body axes; "
        "default: [spacecraft] panel_normals_body when the case gives it, else the six faces")
    sigma_panel_Am2: float = _f(0.01, "prior 1-sigma of each component of each face's dipole at normal incidence, "
                                "A m^2", minimum=0.0)
    sigma_panel_walk_Am2: float = _f(1e-6, "random-walk density of the face dipoles, A m^2 / sqrt(s)", minimum=0.0)
    panels_sigma_dipole_Am2: float = _f(3e-5, "dipole random-walk density of the panels model (the faces carry "
                                        "the fast part), A m^2 / sqrt(s)", minimum=0.0)
    panels_sigma_dipole_accel: float = _f(3e-6, "density of the noise driving the panels model's dipole rate, "
                                          "A m^2 / s^1.5; 0: no rate state", minimum=0.0)
    panels_sigma_dipole_rate0: float = _f(1e-4, "prior 1-sigma of that dipole rate, A m^2 / s", minimum=0.0)
    start_bank: str = _f("auto", "starts: auto (the seed, if any, and the blind roll hypotheses compete over "
                         "burn_in_s by innovation likelihood) or off (the seed alone; blind: the identity)",
                         choices=("auto", "off"))
    roll_hypotheses: int = _f(12, "blind starts: rolls about the first measured field direction", minimum=1)
    rate_window_s: float = _f(30.0, "blind starts: span of the body-field motion the initial rate is fitted to, s",
                              minimum=0.0, exclusive_minimum=True)
    burn_in_s: float = _f(600.0, "span over which the starts compete, s", minimum=0.0, exclusive_minimum=True)


@dataclass(frozen=True)
class WindowSettings:
    """Table ``[windows]``: the sliding-window smoother for long arcs."""

    length_s: float = _f(5400.0, "window length, s (3600 and 5400 measured on eight long arcs: docs/design/windows.md)",
                         minimum=0.0, exclusive_minimum=True)
    overlap_s: float = _f(600.0, "overlap of consecutive windows, s", minimum=0.0)
    max_gap_s: float = _f(600.0, "longest telemetry gap bridged by the dynamics; longer starts a new segment, s",
                          minimum=0.0, exclusive_minimum=True)
    extend_s: float = _f(600.0, "a window's span beyond what the previous one solved is reached in stages: "
                         "the first this much past it, each next doubling, each warm-started from the last "
                         "(open-loop prediction over a whole window step loses the basin), s", minimum=0.0,
                         exclusive_minimum=True)


#: Case-file table name -> settings dataclass.
TABLES: dict[str, type] = {
    "smoother": SmootherSettings,
    "seed": SeedSettings,
    "ekf": EkfSettings,
    "windows": WindowSettings,
}


def describe(cls) -> list[tuple[str, object, str]]:
    """(name, default, doc) of every field of a settings dataclass, for docs and `--help`."""
    return [(f.name, f.default, f.metadata.get("doc", "")) for f in fields(cls)]
