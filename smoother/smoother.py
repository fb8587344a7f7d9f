"""The batch smoother of one arc, with no initial guess: the search around the NLP of `smoother.nlp`.

The DE seed (`seed.search`) gives a start on a sub-arc; `continuation` grows
the fit from it to the whole arc in stages, each solved by IPOPT; the
acceptance test trusts a fit only when IPOPT converged and its robust
chi-square per reading says the residuals are noise, and re-seeds otherwise
(`find_solution`).  An accepted answer is then checked against the simpler
model (`_rigid_check`), the faces against the walk (`_faces_check`, and again
once the sensing axes are calibrated, `adapt_faces`), and,
when it is weakly determined or came after starts that led nowhere, against
starts turned about the field (`_turned_opinions`); white fits far from the
answer make its status say ambiguous (`distinct_white_fits`).  `smooth` is
the entry point: the estimate of one arc with its status, events and timings.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import attitude as att
from . import dynamics as dyn
from . import sensing
from .arc import Arc
from .errors import SmootherError
from .covariance import covariance_root, linearisation, slot_covariances, _theta_map, to_estimate, _z0_map
from .nlp import (
    choose_model, FE_SCALE_NT, Initial, initial_from, knot_times, make_layout, make_model, nodes_from_track,
    _p_slice, panel_normals, Prior, propagate_nodes, _run_solver, Solution, solve, stage_dipole, Track, with_step_for,
)
from .observability import LONG_ARC_S, WEAK_FRACTION, WEAK_SIGMA_DEG, weak_axis
from .results import Estimate
from .seed import SEED_RMS_HOPELESS
from .settings import SmootherSettings


def describe_progress(*args, brief: bool = False) -> str | None:
    """The text of one progress call of `find_solution`'s protocol, or None for a call not shown.

    The protocol: ``("de", generation, best cost)`` from the DE search (shown every tenth generation),
    ``("polish", sub-arc s, best cost)`` after its polish, and a continuation stage's record (a dict with
    ``length_s``, ``status``, ``iterations``, ``chi2`` and, where it differs, ``chi2_robust`` and ``model``).
    ``brief``: the short form a progress bar's postfix holds (no costs, iterations or status).
    """
    if len(args) == 3 and args[0] == "de" and args[1] % 10 == 0:
        return f"seed: DE generation {args[1]}" + ("" if brief else f", best cost {args[2]:.4g}")
    if len(args) == 3 and args[0] == "polish":
        return (f"seed: polished on {args[1]} s" if brief else
                f"seed: polished on the first {args[1]} s, best cost {args[2]:.4g}")
    if len(args) == 1 and isinstance(args[0], dict) and "length_s" in args[0]:
        s = args[0]
        if brief:
            return f"{s['length_s']:.0f} s solved, chi2/n {s.get('chi2', float('nan')):.3g}"
        robust = f" (robust {s['chi2_robust']:.3g}, the acceptance test's)" if "chi2_robust" in s else ""
        model = f", {s['model']} model" if s.get("model") else ""
        return (f"smoother: {s['length_s']:.0f} s solved{model}, {s['status']}, {s['iterations']} iterations, "
                f"chi2/n {s['chi2']:.3g}{robust}")
    return None


#: Step of the propagation that finds the fastest rate of a start (`continuation`), s.
RATE_PROBE_STEP_S = 2.0


#: Two stage fits of one span whose node attitudes differ by less than this RMS (deg) are one minimum: a
#: start reaching a failed start's fit follows it (the repeated fits measured equal to four digits).
REPEAT_RMS_DEG = 1.0


class FailedFits:
    """The stage fits of the starts that led nowhere, so that a start reaching one of them is dropped there.

    A 12U arc (docs/design/smoother.md, "a search whose candidates are one
    valley") had all nine starts (ten polished candidates 97-125 deg from the
    truth, along one valley of the 2-min sub-arc) reach the same 240-s fit and
    the same 1920-s one, each abandoned there after ~30 s of solves.
    ``current`` collects the fits (node quaternions by span) of the start
    under way; `fail` files them under a label.
    """

    def __init__(self):
        self.failed: list[tuple[str, dict]] = []
        self.current: dict = {}

    def begin(self) -> None:
        self.current = {}

    def record(self, length_s: float, q_nodes: np.ndarray) -> None:
        self.current[round(float(length_s), 3)] = np.array(q_nodes, float)

    def fail(self, label: str) -> None:
        self.failed.append((label, self.current))
        self.current = {}

    def repeats(self, length_s: float, q_nodes: np.ndarray) -> dict | None:
        """The failed start whose fit of this span lies within `REPEAT_RMS_DEG` of ``q_nodes``, or None."""
        for label, fits in self.failed:
            q = fits.get(round(float(length_s), 3))
            if q is None or q.shape != q_nodes.shape:
                continue
            rms = float(np.sqrt(np.mean(node_angles_deg(q, q_nodes) ** 2)))
            if rms < REPEAT_RMS_DEG:
                return {"start": label, "rms_deg": rms}
        return None


def node_angles_deg(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Angles (deg) between two sets of node quaternions (N, 4), not necessarily of unit norm."""
    return np.degrees(att.error_angle_rad(qa / np.linalg.norm(qa, axis=1, keepdims=True),
                                          qb / np.linalg.norm(qb, axis=1, keepdims=True)))


def continuation(arc: Arc, inertia: dyn.Inertia, settings: SmootherSettings, start: "Initial",
                 t_start_s: float, covered_s: float, sigma: float, dipole: str,
                 prior: Prior | None = None, progress=None, resolve=None,
                 failed: FailedFits | None = None) -> tuple[Solution, list[dict]]:
    """Solve on arcs growing from ``covered_s`` by doubling until the whole arc, each from the last.

    ``start`` holds the state at ``t_start_s`` (one node) and constant k, c, m.
    ``resolve``: settings -> settings, applied before the first stage that
    fits the random-walk model (`PanelsChoice`: ``panels = "auto"`` is
    decided only when a stage needs it).  ``failed``: the fits of earlier
    starts that led nowhere; this start's fits are recorded in it, and an
    intermediate stage that reaches one of them is abandoned (its record's
    ``repeats`` names the start).  Returns the final solution and a record
    per stage.
    """
    stages = []
    L = max(covered_s, settings.shooting_interval_s)
    full = arc.t_s[-1] - t_start_s
    lengths = []
    while True:
        L = min(2 * L, full)
        lengths.append(L)
        if L >= full:
            break
    x_start = start.x_nodes[0]
    k, c, m = start.k, start.c_knots[0], start.m_knots[0]
    # the RK4 step from the fastest rate of the start's trajectory over the whole arc (torque-free motion
    # alone changes |ω| along the polhode by up to the inertia ratio)
    t_rate = t_start_s + np.arange(0.0, full + settings.shooting_interval_s, settings.shooting_interval_s)
    traj = propagate_nodes(x_start, t_start_s, t_rate, arc, m, inertia, RATE_PROBE_STEP_S)
    settings = with_step_for(settings, np.vstack([x_start[None], traj]))
    prev: Solution | None = None
    white = False            # the last stage was rigid and its residuals white noise
    prev_white = False       # the last stage's residuals were white noise, whichever its model
    for i, L in enumerate(lengths):
        sub = arc.slice(t_start_s, t_start_s + L)
        last = i == len(lengths) - 1
        # early stages fit the rigid model: on a short span the random walks buy little fit but let a slow
        # rotator's attitude slide about the field direction into a wrong basin (global-convergence draw 21);
        # past rigid_stage_s it goes on while its fit stays white (the data need no random walks yet), so a
        # rigid arc never pays for the walks' solves and the rigid refit
        early = not last and L <= settings.rigid_stage_s
        rigid_stage = early or (white and settings.rigid_check)
        # the field error joins past rigid_stage_s: a ~0.04-deg correction that matters for the final fit,
        # not for the basin, and on a few minutes of data it mimics attitude (global-convergence draw 15,
        # 0.22 deg/s: with it every 240-s stage diverged to Invalid_Number_Detected or its iteration limit)
        base = dataclasses.replace(settings, field_error_nT=0.0) if early else settings
        if not rigid_stage and resolve is not None:
            base = resolve(base)
        # a rigid stage holds no faces whatever the case's panels (as an unresolved "auto" gives): the panel
        # currents are dipole variation, and 18 face dipoles on the first minutes let the attitude wander
        # (holdout-combined draw 0, a windowed run whose filter bank chose the faces before its first window:
        # the 240-s stage took 54 iterations, the whole window slid 30 deg at a white-looking robust chi2/n
        # 1.21; with face-free rigid stages, the same window 0.17 deg at 1.15)
        stage_settings = rigid_settings(dataclasses.replace(base, panels="off")) if rigid_stage else base
        model = make_model(stage_settings, t_start_s, sub.t_s[-1], stage_dipole(dipole, L, stage_settings))
        layout = make_layout(sub.t_s, settings.shooting_interval_s, settings.max_step_s, t_start_s=t_start_s)
        xn = None if prev is not None else \
            propagate_nodes(x_start, t_start_s, layout.node_t_s, arc, m, inertia, settings.max_step_s)

        def start_of(model):
            if prev is None:
                return Initial(x_nodes=xn, k=k, c_knots=np.repeat(np.atleast_2d(c), len(model.bias_knots_s), axis=0),
                               m_knots=np.repeat(np.atleast_2d(m), len(model.dipole_knots_s), axis=0))
            return initial_from(prev, layout, model, arc, inertia, settings.max_step_s)

        init = start_of(model)
        st = stage_settings if last else dataclasses.replace(stage_settings, max_iter=min(
            settings.stage_max_iter, settings.max_iter))
        sol = solve(sub, inertia, st, model, init, sigma, prior=prior, layout=layout)
        chi2r = sol.chi2_robust(sigma)
        limit = max(settings.chi2_accept, STAGE_CHI2)
        fallback = None
        n_read = int(np.sum(sol.layout.reading >= 0))
        white_fit = sol.success and chi2r <= white_limit(n_read)
        if rigid_stage and (chi2r > limit or (not early and not white_fit)):
            # the rigid model could not reach this span from the last (global-convergence draw 18, 0.65 deg/s:
            # the 480-s stage hit its iteration limit at chi2/n 270-880 from a right 240-s basin), or past
            # rigid_stage_s its fit is no longer white: the random walks take over from the last stage
            fallback = {"rigid_chi2_robust": chi2r, "rigid_status": sol.status, "rigid_solve_s": sol.solve_s}
            if resolve is not None:
                base = resolve(base)
            model = make_model(base, t_start_s, sub.t_s[-1], stage_dipole(dipole, L, base))
            init = start_of(model)
            st = base if last else dataclasses.replace(base, max_iter=min(settings.stage_max_iter,
                                                                          settings.max_iter))
            sol = solve(sub, inertia, st, model, init, sigma, prior=prior, layout=layout)
            chi2r = sol.chi2_robust(sigma)
            rigid_stage = False
        rescue = None
        # the last stage fitted the noise and this one, grown from it, does not: the propagation led the new
        # span into another minimum (a 4U at 3 deg/s, holdout-6h draw 1: 1920 s white at 1.00, 3840 s at 1.80,
        # its attitude 100-180 deg off over 2400-4200 s), rescued as a failed stage is
        lost = sol.success and prev_white and chi2r > white_limit(n_read)
        if (not sol.success or lost) and not rigid_stage and prev is not None and prev.success:
            # the open-loop propagation from the last stage led the solve astray (the flare case's 1920-s
            # stage ran 60 iterations of O(1) attitude steps): start it again from the filter run on from the
            # last stage, as a window starts.  Only as a rescue: started so on every stage, the filter's drift
            # about the field direction led two slow rotators of the global-convergence sweep to white fits
            # 180 deg off (docs/design/smoother.md).  The last stage too (varied-missions draw 22, a 3U at
            # 2.3 deg/s: the whole arc grown from a right 1920-s stage went 85 deg off in 179 iterations and
            # the arc was rejected after every re-seed; from the filter it converges in 10)
            track = filter_track(prev, arc, float(sub.t_s[-1]), inertia, st, sigma)
            if track is not None:
                sol_f = solve(sub, inertia, st, model, initial_from(prev, layout, model, arc, inertia,
                                                                    settings.max_step_s, track=track),
                              sigma, prior=prior, layout=layout)
                chi2_f = sol_f.chi2_robust(sigma)
                rescue = {"propagated_status": sol.status, "propagated_chi2_robust": chi2r,
                          "propagated_iterations": sol.iterations, "propagated_solve_s": sol.solve_s,
                          "filter_status": sol_f.status, "filter_chi2_robust": chi2_f, "kept": False}
                if sol_f.success and chi2_f < chi2r:
                    sol, chi2r, rescue["kept"] = sol_f, chi2_f, True
        white = rigid_stage and white_fit          # False after a fallback: the stage is no longer rigid
        prev_white = sol.success and chi2r <= white_limit(n_read)
        stages.append({"length_s": float(L), "status": sol.status, "iterations": sol.iterations,
                       "chi2": sol.chi2, "chi2_robust": chi2r, "n_readings": n_read, "build_s": sol.build_s,
                       "solve_s": sol.solve_s, "success": sol.success})
        if fallback is not None:
            stages[-1]["rigid_fallback"] = fallback
        if rescue is not None:
            stages[-1]["filter_rescue"] = rescue
        if rigid_stage:
            stages[-1]["model"] = "rigid"
        if progress is not None:
            progress(stages[-1])
        prev = sol
        if failed is not None:
            failed.record(L, sol.x_nodes[:, :4])
            repeat = None if last else failed.repeats(L, sol.x_nodes[:, :4])
            if repeat is not None:
                # the same minimum as a start that led nowhere: from here it goes where that one went
                stages[-1]["abandoned"] = True
                stages[-1]["repeats"] = repeat
                break
        # an intermediate stage only has to show a right basin (a model switch or the stage's iteration
        # limit can leave it short of the noise level); the final fit is judged by chi2_accept
        if chi2r > limit and not last:
            # a wrong basin does not get better by growing the arc: give up on this start early
            stages[-1]["abandoned"] = True
            break
    return prev, stages


@dataclass
class Found:
    """What `find_solution` returns: the best solution, whether it is accepted, and its record."""

    solution: Solution
    chi2_robust: float
    accepted: bool
    stats: dict
    #: the refused answer's calibration of the sensing axes where `find_solution` already tried it
    #: (`sensing_calibration`: the solution or None, and the record), for `adapt_sensing`; not written anywhere
    calibrated: tuple | None = field(default=None, repr=False)


class Answer(NamedTuple):
    """A whole-arc fit standing as the answer: the solution, its robust chi2/n and the index of its attempt."""

    solution: Solution
    chi2_robust: float
    attempt: int


@dataclass
class Search:
    """One arc's search for its answer: what every start is solved against, and what the starts gave.

    ``attempts``: a record per continuation run (the stats' ``attempts``); ``events``: the log lines;
    ``white_fits``: (where from, node quaternions, robust chi2/n) of every whole-arc fit that was white
    noise, for `distinct_white_fits`.
    """

    arc: Arc
    inertia: dyn.Inertia
    sigma: float
    dipole: str
    progress: object = None
    attempts: list = field(default_factory=list)
    events: list = field(default_factory=list)
    white_fits: list = field(default_factory=list)

    def solve_from(self, settings: SmootherSettings, start: "Initial", covered_s: float,
                   **kw) -> tuple[Solution, list[dict]]:
        """`continuation` over the whole arc from ``start`` (its state at the arc's first reading)."""
        return continuation(self.arc, self.inertia, settings, start, float(self.arc.t_s[0]), covered_s,
                            self.sigma, self.dipole, progress=self.progress, **kw)

    def record(self, candidate, sol: Solution, chi2_robust: float, stages: list[dict],
               seed_rms: float = float("nan")) -> bool:
        """File a continuation run (its fit ``sol`` of robust chi2/n ``chi2_robust``) as the next attempt;
        whether it reached the whole arc."""
        whole = not stages[-1].get("abandoned", False)
        self.attempts.append({"candidate": candidate, "seed_rms": seed_rms, "chi2": sol.chi2,
                              "chi2_robust": chi2_robust, "status": sol.status,
                              "stages": stages, "whole_arc": whole})
        return whole


#: How many of `find_solution`'s re-searches lengthen the search's sub-arc and generations (1.5x each); the later
#: ones keep that length, with other streams.  A search's cost grows as both, 2.25x a re-search: holdout-combined
#: draw 1's eight re-searches reached a 3075-s sub-arc and 1537 generations, 2805 s of seed for a window, and no
#: search past 405 s was measured to find a basin the shorter ones missed (the 12.4-deg/s arc of 2026-12-24:
#: every longer one failed the same way; holdout-defects draw 2 at 529e1b9: its 405-, 607-s ones hopeless).
RESEARCH_GROWTHS = 3


def find_solution(arc: Arc, inertia: dyn.Inertia, settings: SmootherSettings, seed_settings, sigma: float,
                  progress=None, seed_result=None) -> Found:
    """Reconstruct one arc with no initial guess: DE seed, continuation, acceptance test, re-seeds.

    A solve is accepted only when IPOPT converged and its robust chi-square per
    reading is below ``chi2_accept`` (IPOPT can report success at a wrong
    minimum, and stop at its iteration limit in one at the noise level:
    global-convergence draw 40, 141 deg off at chi2/n 1.44); otherwise
    the next polished seed candidate is tried, up to ``max_reseeds`` times.
    ``seed_result``: the DE search of this arc with ``seed_settings`` when the
    caller already ran it.
    """
    from . import seed as seedmod

    dipole = choose_model(settings, arc.duration_s)
    search = Search(arc, inertia, sigma, dipole, progress)
    events, attempts = search.events, search.attempts
    sd = seed_result if seed_result is not None else \
        seedmod.search(arc, inertia, seed_settings, progress=progress, sigma=sigma)
    events.extend(sd.notes)
    seed_settings = dataclasses.replace(seed_settings, max_rate_deg_s=sd.max_rate_deg_s)   # as wide as it searched
    searches = [sd]              # every DE search of the arc, for the stats
    chooser = PanelsChoice(arc, inertia, sd, events)
    failed = FailedFits()
    calibrations = {}            # attempt -> its refused fit's `sensing_calibration`, where tried
    best = None
    tried = 0
    second = None                # the attempt whose accepted fit asked for a second opinion
    for attempt in range(settings.max_reseeds + 1):
        cand = None
        if attempt == 0:
            cand = sd
        elif tried + 1 < len(sd.candidates):
            tried += 1
            cand = seedmod.seed_from_candidate(sd.candidates[tried], arc, inertia, sd.covered_s,
                                               seed_settings.step_s, sigma=sigma)
            if cand.rms > SEED_RMS_HOPELESS * sigma:
                # candidates come best first: this and the rest do not fit the sub-arc (global sweep draw 8:
                # nine candidates at 5-100 sigma, each costing a 240-s stage); search again instead
                events.append(f"seed candidates {tried}+ fit the sub-arc at {cand.rms / sigma:.3g} sigma RMS or "
                              f"worse: searching again")
                cand = None
        if cand is None:
            # every useful polished candidate tried: search again, longer sub-arc, more generations,
            # other random stream
            grow = 1.5 if len(searches) <= RESEARCH_GROWTHS else 1.0
            seed_settings = dataclasses.replace(seed_settings, seed=seed_settings.seed + 1000 * attempt,
                                                subarc_s=grow * seed_settings.subarc_s,
                                                generations=int(grow * seed_settings.generations))
            # one stream a bound: this search is itself a new stream, on a longer sub-arc, and a case whose
            # searches keep missing would otherwise pay `seed.SEARCH_STREAMS` times for each of them
            sd = seedmod.search(arc, inertia, seed_settings, progress=progress, sigma=sigma, streams=1)
            events.extend(sd.notes)
            seed_settings = dataclasses.replace(seed_settings, max_rate_deg_s=sd.max_rate_deg_s)
            searches.append(sd)
            tried = 0
            cand = sd
        k0 = cand.k
        if not k0 > 0:
            # the sub-arc's best fit with k >= 0 is k = 0: the candidate's field does not follow the readings (a
            # rate beyond the search's bounds); a zero scale is no start, so the readings' own scale starts it
            k0 = scale_guess(arc)
            events.append(f"seed candidate {attempt} fits the sub-arc only with k = 0: started at the readings' "
                          f"scale {k0:.3g}")
        start = Initial(x_nodes=cand.x0[None], k=k0, c_knots=cand.c[None], m_knots=cand.m_body_Am2[None])
        chooser.seed = sd
        failed.begin()
        sol, stages = search.solve_from(settings, start, cand.covered_s, resolve=chooser, failed=failed)
        settings = chooser(settings) if chooser.record is not None else settings
        chi2r = sol.chi2_robust(sigma)
        whole = search.record(attempt, sol, chi2r, stages, cand.rms)
        white = chi2r <= white_limit(int(np.sum(sol.layout.reading >= 0)))
        if whole and white:
            search.white_fits.append((f"seed candidate {attempt}", sol.x_nodes[:, :4].copy(), chi2r))
        # only a solve over the whole arc can be the answer; an abandoned one is kept only as a last resort;
        # among converged fits one of the rigid model that is white noise comes first (the simpler model that
        # explains the readings, as in `_rigid_check`), then the lowest chi-square
        rigid_white = white and stages[-1].get("model") == "rigid"
        rank = (not whole, not sol.success, not rigid_white, chi2r)
        if best is None or rank < best[2]:
            if second is not None and best is not None:
                events.append(f"seed candidate {attempt}'s fit replaces candidate {second}'s: "
                              + ("the rigid model, white noise" if rigid_white else
                                 f"robust chi2/n {chi2r:.4g} against {best[1]:.4g}"))
            best = (sol, chi2r, rank, stages)
            best_from = (start, cand.covered_s)
            best_attempt = len(attempts) - 1
        if second is not None:
            break                # the second opinion is in, whatever it says
        if not whole:
            repeat = stages[-1].get("repeats")
            if repeat is not None:
                # the search's next candidates are worse fits of its sub-arc, most often along the same valley
                # (the 12U arc of `FailedFits`: all ten): a new, longer search is the better bet
                tried = len(sd.candidates)
                events.append(f"seed candidate {attempt} abandoned at {stages[-1]['length_s']:.0f} s: its fit is "
                              f"{repeat['start']}'s, which led nowhere ({repeat['rms_deg']:.2g} deg RMS apart); "
                              f"the search's other candidates skipped")
            else:
                events.append(f"seed candidate {attempt} abandoned at {stages[-1]['length_s']:.0f} s: robust "
                              f"chi2/n = {chi2r:.3g} > {settings.chi2_accept:g}")
            failed.fail(f"seed candidate {attempt}")
            continue
        if chi2r <= settings.chi2_accept and sol.success:
            frac = _weak_fraction(sol, arc) if attempt < settings.max_reseeds else 0.0
            if frac > WEAK_FRACTION and arc.duration_s >= LONG_ARC_S:
                # the rotation about the field rides on the modelled torques alone: another start may fit as
                # well far away (global-convergence draw 37, 0.26 deg/s: its first start converged 75 deg off
                # at robust chi2/n 0.92 with the walks, the next one to the truth with the rigid model, 0.94)
                second = attempt
                events.append(f"the fit from seed candidate {attempt} is weakly determined ({100 * frac:.0f} % "
                              f"of the readings above {WEAK_SIGMA_DEG:g} deg about their weakest axis): one more "
                              f"start for a second opinion")
                continue
            break
        why = f"robust chi2/n = {chi2r:.3g} > {settings.chi2_accept:g} ({sol.status})" if chi2r > \
            settings.chi2_accept else f"the solver stopped with {sol.status} (robust chi2/n = {chi2r:.3g})"
        if best_attempt == len(attempts) - 1 and sol.success:
            # every start meets the same sensing axes: where they account for the refusal, re-seeding is no use
            # (1 deg of tilt on a 1-h arc: eight starts and 444-896 s, all refused, before the calibration made
            # the first one 0.24 deg)
            calibrated = calibrations[best_attempt] = sensing_calibration(sol, chi2r, False, arc, settings, sigma)
            if calibrated is not None and calibrated[0] is not None:
                events.append(f"solve from seed candidate {attempt} not accepted: {why}; the sensing axes account "
                              f"for it (score {calibrated[1]['score']:.4g}): no re-seed, the answer calibrated")
                break
        events.append(f"solve from seed candidate {attempt} not accepted: {why}; re-seeding from the next candidate")
        failed.fail(f"seed candidate {attempt}")
    sol, chi2r, rank, best_stages = best
    accepted = chi2r <= settings.chi2_accept and not rank[0] and sol.success
    choice = None
    refuted = _rigid_refuted(best_stages) if accepted else None
    if accepted and settings.rigid_check and refuted is not None:
        # the rigid model already failed to fit a first part of the arc to the noise: the whole arc, which
        # holds those readings, will not fit it either (the flare case: 3.72 on 960 s, 6.66 on the whole)
        choice = {"chosen": "flexible", "flexible_chi2_robust": chi2r, "rigid_refuted_by_stage": refuted}
        events.append(f"rigid model not tried on the whole arc: its fit of the first {refuted['length_s']:.0f} s "
                      f"was not white noise (robust chi2/n {refuted['chi2_robust']:.3g} > "
                      f"{refuted['limit']:.3g})")
    elif accepted and settings.rigid_check:
        (sol, chi2r, best_attempt), choice = _rigid_check(Answer(sol, chi2r, best_attempt), search, settings)
        scores = (f"; score {choice['rigid_score']:.1f} against the flexible fit's {choice['flexible_score']:.1f}"
                  if "rigid_score" in choice else "")
        if choice["chosen"] == "rigid" and "rigid_status" not in choice:
            events.append(f"rigid model throughout: the continuation's fit stayed white noise (robust chi2/n "
                          f"{chi2r:.3g}, limit {choice['limit']:.3g}){scores}; the random walks were not needed")
        elif choice["chosen"] == "rigid":
            events.append(f"rigid model kept: robust chi2/n {choice['rigid_chi2_robust']:.3g} is white noise "
                          f"(limit {choice['limit']:.3g}); the random-walk model gave "
                          f"{choice['flexible_chi2_robust']:.3g}{scores}")
        elif "rigid_score" in choice:
            events.append(f"the random walks kept: the rigid fit was white noise (robust chi2/n "
                          f"{choice['rigid_chi2_robust']:.3g}) but the flexible one fits better for its freedom "
                          f"(robust chi2/n {choice['flexible_chi2_robust']:.3g}){scores}")
    faces = None
    if accepted and (choice is None or choice["chosen"] != "rigid") and chooser.record is not None \
            and chooser.record["chosen"] == "walk":
        # the filter bank's likelihood chose the walk; the smoother's own fits decide (a slow 6U of a varied-missions
        # sweep: the walk fitted white 90 deg off, the faces 0.36 deg, where the bank preferred the walk by 16)
        (sol, chi2r, best_attempt), settings, faces = _faces_check(Answer(sol, chi2r, best_attempt), best_from,
                                                                   search, settings)
        if faces["chosen"] == "panels":
            search.white_fits = []    # the walk's fits: another model's, not other answers of this one
            events.append(f"process model by the smoother's fits: panels (robust chi2 + 2 effective parameters "
                          f"{faces['panels_score']:.1f} against the walk's {faces['walk_score']:.1f})")
        else:
            events.append(f"process model by the smoother's fits: walk (score {faces['walk_score']:.1f} against "
                          f"the panels' {faces['panels_score']:.1f}; " + faces.get("why", "") + ")")
    if accepted and arc.duration_s >= LONG_ARC_S and settings.second_opinions:
        frac = _weak_fraction(sol, arc)
        why = None
        if frac > WEAK_FRACTION:
            why = (f"the answer is weakly determined ({100 * frac:.0f} % of the readings above {WEAK_SIGMA_DEG:g} "
                   f"deg about their weakest axis)")
        elif failed.failed:
            # starts that led nowhere show the arc has valleys a search's best candidates fall into; the start
            # that got through is the first that did, not the best there is (varied-missions draw 17, a 3U at
            # 0.64 deg/s: after two failed starts a new search's converged white and well determined 74 deg
            # off, robust chi2/n 0.968; its start turned 180 deg about the field fitted at 0.940, 0.50 deg off)
            why = (f"the answer came after {len(failed.failed)} start{'s' * (len(failed.failed) > 1)} that led "
                   f"nowhere ({', '.join(label for label, _ in failed.failed)})")
        if why is not None:
            sol, chi2r, best_attempt = _turned_opinions(Answer(sol, chi2r, best_attempt), best_from[1], why,
                                                        search, settings)
    attempts[best_attempt]["answer"] = True
    stats = {
        "dipole_model": dipole, "chi2_per_reading": sol.chi2, "chi2_robust": chi2r,
        "n_readings": int(np.sum(sol.layout.reading >= 0)),
        "seed": {"wall_s": sum(r.wall_s for r in searches), "evaluations": sum(r.evaluations for r in searches),
                 "rms": sd.rms, "covered_s": sd.covered_s, "widenings": sum(r.widenings for r in searches),
                 "restarts": sum(r.restarts for r in searches),
                 "max_rate_deg_s": sd.max_rate_deg_s,
                 "compiled_step": seedmod.step_compiled(inertia),
                 "cost_history": sd.history},
        "attempts": attempts, "events": events, "iterations": sol.iterations,
        "build_s": sum(s["build_s"] for a in attempts for s in a["stages"]),
        "solve_s": sum(_stage_solve_s(s) for a in attempts for s in a["stages"]),
        "accepted": accepted, "model_choice": choice, "panels_choice": chooser.record, "faces_check": faces,
        "panels": settings.panels,
    }
    kept = rigid_kept_warning(choice) if accepted else None
    if kept is not None:
        stats.setdefault("warnings", []).append(kept)
    ambiguity = distinct_white_fits(search.white_fits, sol.x_nodes[:, :4]) if accepted else None
    if ambiguity is not None:
        stats["ambiguity"] = ambiguity
        stats.setdefault("warnings", []).append(
            f"the readings do not single out this attitude: the fit from {ambiguity['candidate']} "
            f"was white noise as well (robust chi2/n {ambiguity['chi2_robust']:.4g} against "
            f"{chi2r:.4g}) and lies {ambiguity['rms_deg']:.3g} deg RMS from it (max {ambiguity['max_deg']:.3g}); "
            f"the sigma describes only the neighbourhood of the answer")
    if settings.panels == "auto":
        events.append("process model not chosen (panels = \"auto\"): every stage fitted the rigid model, "
                      "which has neither random walks nor faces")
    if accepted and chi2r > 2.0:
        events.append(f"accepted with robust chi2/n = {chi2r:.3g}: the readings hold more than white noise "
                      f"(unmodelled field, bias or dipole variation)")
    return Found(solution=sol, chi2_robust=chi2r, accepted=bool(accepted), stats=stats,
                 calibrated=None if accepted else calibrations.get(best_attempt))


def rigid_kept_warning(choice: dict | None) -> str | None:
    """The warning of an answer whose rigid refit was kept over the random-walk fit (`_rigid_check`), else None.

    The rigid model holds no process torque and no dipole variation between its knots: what the spacecraft
    has of them the attitude absorbs about the field, where no residual shows it, and the sigma does not
    cover it.  Written for varied-missions draws 7 and 19 (errors 0.30 and 0.59 deg against 0.07- and
    0.30-deg sigmas, NEES 14 and 10); neither the correlated-residual sandwich, nor a consider covariance
    scaled by REML, nor model averaging widened them (docs/design/smoother.md).  An answer that stayed rigid
    through the continuation (no flexible fit to compare: the model-consistent arcs) is not warned, and
    at ed83d5c draws 7 and 19 are such answers too (no sweep run is known to take this branch now).
    """
    if not choice or choice.get("chosen") != "rigid" or "rigid_status" not in choice:
        return None
    return (f"the rigid model (no process torque, no dipole variation between its knots) was kept over the "
            f"random-walk fit (robust chi2/n {choice['rigid_chi2_robust']:.4g} against "
            f"{choice['flexible_chi2_robust']:.4g}): the sigma assumes the spacecraft has no torque the rigid model "
            f"lacks; where it has, the attitude absorbs it about the field and the error can be 2-3x the sigma")


def _stage_solve_s(stage: dict) -> float:
    """A stage's solve time with the attempts it replaced (a rigid fit that fell back, a propagated start rescued)."""
    return (stage["solve_s"] + stage.get("rigid_fallback", {}).get("rigid_solve_s", 0.0)
            + stage.get("filter_rescue", {}).get("propagated_solve_s", 0.0))


def effective_parameters(sol: Solution) -> float:
    """The readings' effective number of parameters, tr(H): the sum of their leverages at the solution.

    H = J_r Z (Zᵀ JᵀJ Z)⁻¹ Zᵀ J_rᵀ over the readings' rows J_r of the Jacobian (the priors' rows are the
    rest of J), so a parameter the priors hold counts less than one (Hastie & Tibshirani's degrees of
    freedom of a penalised fit).  From the covariance root (`covariance_root`, cached).
    """
    lin = linearisation(sol)
    rows = np.flatnonzero(sol.layout.reading.ravel() >= 0)
    B = np.asarray(lin["J"][rows] @ covariance_root(sol))
    return float(np.sum(B * B))


def fit_score(sol: Solution, sigma: float) -> float:
    """Akaike's criterion of a fit with its effective parameters: robust chi-square + 2 tr(H), lower is better."""
    return float(sol.chi2_robust(sigma) * sol.readings_residuals.size + 2.0 * effective_parameters(sol))


def _faces_check(answer: Answer, best_from: tuple, search: Search,
                 settings: SmootherSettings) -> tuple[Answer, SmootherSettings, dict]:
    """Solve the arc again with the faces (``panels = "on"``) from the answer's seed; keep the better fit.

    Better by `fit_score` (Akaike's criterion with the effective parameters), among fits that converged
    over the whole arc within ``chi2_accept``.  The faces' continuation is recorded as one more attempt.
    ``best_from``: the answer's (start, covered_s).  Returns the kept answer, the settings it was made with
    and the record.
    The faces' continuation hands over from the rigid model at ``rigid_stage_s`` (``rigid_check`` off), so
    the alternative is a fit of the faces model, not a rigid fit that stayed white: the walk's rough dipole
    and a rigid fit are not the only choices (a flare-case variant whose only defect is the dipole's 50 %
    variation: walk 0.477 deg, the rigid fit the faces' continuation ended with 0.241, the faces model 0.183).
    """
    start, covered_s = best_from
    sigma = search.sigma
    alt_settings = dataclasses.replace(settings, panels="on")
    alt, stages = search.solve_from(dataclasses.replace(alt_settings, rigid_check=False), start, covered_s)
    alt_chi2 = alt.chi2_robust(sigma)
    whole = search.record("faces", alt, alt_chi2, stages)
    record = _faces_against_walk(answer.solution, answer.chi2_robust, alt, alt_chi2, whole, settings, sigma)
    if record["chosen"] == "panels":
        return Answer(alt, alt_chi2, len(search.attempts) - 1), alt_settings, record
    return answer, settings, record


def _faces_against_walk(walk: Solution, walk_chi2: float, alt: Solution, alt_chi2: float, usable: bool,
                        settings: SmootherSettings, sigma: float, **extra) -> dict:
    """The record of the faces' fit ``alt`` against the walk's ``walk`` (`_faces_check`, `faces_refit`): the
    faces chosen where their fit is ``usable`` (the caller's own condition), converged within ``chi2_accept``,
    and scores lower by `fit_score`.  ``extra`` items follow the fits' status in the record."""
    record = {"walk_chi2_robust": walk_chi2, "panels_chi2_robust": alt_chi2, "panels_status": alt.status,
              **extra, "walk_score": fit_score(walk, sigma), "chosen": "walk"}
    if not (usable and alt.success and alt_chi2 <= settings.chi2_accept):
        record["panels_score"] = float("inf")
        record["why"] = f"the faces' fit ended {alt.status} at robust chi2/n {alt_chi2:.3g}"
        return record
    record["panels_score"] = fit_score(alt, sigma)
    if record["panels_score"] < record["walk_score"]:
        record["chosen"] = "panels"
    return record


#: Turns (deg) about the body-frame field at the first node of the starts that give a weakly determined answer
#: its second opinions (`_turned_opinions`).
TURNED_STARTS_DEG = (90.0, 180.0, 270.0)


def turned_start(sol: Solution, arc: Arc, angle_deg: float) -> "Initial":
    """The answer's state at its first node turned by ``angle_deg`` about the body-frame field there.

    ``q' = q(α b̂) ⊗ q`` with ``b̂`` the body-frame field direction: the body-frame field at that instant, the
    body rate, dipole, scale and offsets are the answer's, so the first readings fit as before; only the
    rotation about the field, which the readings see only through the dynamics, differs.
    """
    x0 = np.asarray(sol.x_nodes[0], dtype=float).copy()
    b_gcrf, _ = arc.env_at(np.array([float(sol.layout.node_t_s[0])]))
    b_body = att.rotate(x0[None, :4] / np.linalg.norm(x0[:4]), b_gcrf)[0]
    turn = att.from_rotvec(np.radians(angle_deg) * b_body / np.linalg.norm(b_body))
    x0[:4] = att.multiply(turn, x0[:4] / np.linalg.norm(x0[:4]))
    return Initial(x_nodes=x0[None], k=float(sol.k), c_knots=np.atleast_2d(sol.c_knots)[:1].copy(),
                   m_knots=np.atleast_2d(sol.m_knots)[:1].copy() if sol.model.dipole != "none"
                   else np.zeros((1, 3)))


def _turned_opinions(answer: Answer, covered_s: float, why: str, search: Search,
                     settings: SmootherSettings) -> Answer:
    """Second opinions of a doubtful answer (``why``: weakly determined, or found after failed starts) from
    its own start turned about the field.

    The starts that another DE candidate gives often fall into the answer's basin (the varied-missions
    sweep's draw 12, a 3U at 0.21 deg/s: every candidate was ~74 deg off the truth at t0, the answer 62.8 deg
    RMS off, warned weakly determined only).  Turned by `TURNED_STARTS_DEG` about the body-frame field at the
    first node, where the readings cannot tell the starts apart, and solved by the same continuation with the
    answer's settings: on draw 12 the 90-deg start fitted better (robust chi2/n 0.9610 against 0.9626), 2.8 deg
    from the truth with an honest sigma (NEES 1.7); the 180-deg start came back to the answer (on another
    machine state, 2026-12-21, the candidates led 10.3 deg off with a 7.7-deg sigma and the turned starts
    stopped at IPOPT's iteration limit as white as the answer: the status said ambiguous).  A turned fit
    replaces the answer when it is of the same model (rigid or not, `is_rigid`), converged over the whole arc
    and fits better (lower robust chi-square), and the turns that follow start from it; every white one
    joins the search's ``white_fits`` (with the answer's own), so that `distinct_white_fits` reports the
    ambiguity.  Like
    with like: on draw 20 (6U, 0.57 deg/s) a turned start ended rigid and white 1.90 deg off with a 0.29-deg
    sigma (NEES 55), where the faces model's answer is 0.957 deg off with an honest 1.9-deg sigma; on draw 37
    of the global-convergence sweep (0.26 deg/s) the answer is the rigid fit at the truth (robust chi2/n 0.942)
    and a flexible fit 75 deg off fits lower (0.920).  Returns the answer (the given one or a turned fit).
    """
    search.events.append(f"{why}: second opinions from its start turned "
                         f"{'/'.join(f'{a:g}' for a in TURNED_STARTS_DEG)} deg about the field")
    sol = answer.solution
    n = int(np.sum(sol.layout.reading >= 0))
    t1 = float(search.arc.t_s[-1])
    if answer.chi2_robust <= white_limit(n):
        search.white_fits.append(("the answer's own start", sol.x_nodes[:, :4].copy(), answer.chi2_robust))
    for angle in TURNED_STARTS_DEG:
        alt, stages = search.solve_from(settings, turned_start(answer.solution, search.arc, angle), covered_s)
        alt_chi2 = alt.chi2_robust(search.sigma)
        whole = search.record(f"turned {angle:g}", alt, alt_chi2, stages)
        label = f"the start turned {angle:g} deg about the field"
        if whole and alt_chi2 <= white_limit(n) and alt.x_nodes.shape == sol.x_nodes.shape:
            search.white_fits.append((label, alt.x_nodes[:, :4].copy(), alt_chi2))
        if whole and alt.success and alt_chi2 <= settings.chi2_accept and alt_chi2 < answer.chi2_robust and \
                is_rigid(alt, settings, t1) == is_rigid(answer.solution, settings, t1):
            search.events.append(f"the fit from {label} replaces the answer: robust chi2/n {alt_chi2:.4g} against "
                                 f"{answer.chi2_robust:.4g}")
            answer = Answer(alt, alt_chi2, len(search.attempts) - 1)
    return answer


def _weak_fraction(sol: Solution, arc: Arc) -> float:
    """The fraction of the readings whose attitude 1-sigma about the weakest axis exceeds `WEAK_SIGMA_DEG`.

    `observability.assess`'s figure, from the solution's own covariance (both cached for `to_estimate`).
    """
    cov, _ = slot_covariances(sol, covariance_root(sol))
    if not np.all(np.isfinite(cov)):
        return 0.0
    return float(np.mean(weak_axis(cov)[0] > WEAK_SIGMA_DEG))


#: Two white fits of one arc whose node attitudes differ by more than this RMS (deg) are distinct answers.
AMBIGUOUS_RMS_DEG = 5.0


def distinct_white_fits(white_fits: list, q_answer: np.ndarray) -> dict | None:
    """The white fit farthest from the answer when it differs by more than `AMBIGUOUS_RMS_DEG` RMS, else None.

    ``white_fits``: (where the start came from, node quaternions (M+1, 4), robust chi2/n) of every start whose
    whole-arc fit passed for white noise, converged or not (the answer is one of them); ``q_answer`` its node
    quaternions.
    A start rejected only because IPOPT hit its iteration limit can still fit the readings as well as the
    answer far from it: the varied-missions sweep's 3U at 0.23 deg/s (draw 3) was accepted 41 deg RMS off
    the truth with a 1.3-deg sigma after such a start (robust chi2/n 1.021 against 1.018).  Costs no solve.
    """
    far = None
    for attempt, q, chi2r in white_fits:
        if q.shape != q_answer.shape:
            continue
        ang = node_angles_deg(q, q_answer)
        rms = float(np.sqrt(np.mean(ang ** 2)))
        if rms > AMBIGUOUS_RMS_DEG and (far is None or rms > far["rms_deg"]):
            far = {"candidate": attempt, "rms_deg": rms, "max_deg": float(ang.max()),
                   "chi2_robust": float(chi2r)}
    return far


def scale_guess(arc: Arc) -> float:
    """A rough k from the readings alone: their spread about each axis' mean against a tumbling field's.

    A component of a field of magnitude |B| turning every way has RMS |B|/sqrt(3) about its mean; the
    readings' is k times that.  Only a start for the solver where a seed candidate gives none.
    """
    spread = np.sqrt(np.mean([np.var(arc.y[arc.axis == a]) for a in range(3) if np.any(arc.axis == a)]))
    field = np.sqrt(np.mean(np.sum(arc.b_gcrf_nT ** 2, axis=1)) / 3.0)
    return float(spread / field) if spread > 0 else 1.0


#: Abandonment limit of the intermediate continuation stages: wrong basins measured at 20-25, right ones
#: at 1-7 with the flare case's drifting bias and varying dipole (docs/design/smoother.md).
STAGE_CHI2 = 10.0


def filter_track(prev: Solution, arc: Arc, stop_s: float, inertia: dyn.Inertia, settings: SmootherSettings,
                 sigma: float) -> Track | None:
    """The filter run on from a solution's last node to ``stop_s``: the warm start of a new span.

    Starts from the previous solution's state, k, offsets, dipole and faces
    at its last node, with their covariance there (the smoothed estimate at a
    window's end is its filtered one), and runs the filter of the same
    process model (random walks, or the faces) over the new readings.  Its
    posterior trajectory starts the nodes past the previous span: open-loop
    propagation over the ~3000 s of a window's new data loses the basin, so
    without it the span must be reached in stages (`_stage_stops`).
    None when there are fewer than two new readings.  Kept on the solution by its inputs
    (`windows.solve_window` runs the next window's beside this window's covariances).
    """
    key = (float(stop_s), settings, float(sigma))
    hit = prev.tracks.get(key)
    if hit is None or hit[0] is not arc or hit[1] is not inertia:
        prev.tracks[key] = hit = (arc, inertia, _filter_track(prev, arc, stop_s, inertia, settings, sigma))
    return hit[2]


def _filter_track(prev: Solution, arc: Arc, stop_s: float, inertia: dyn.Inertia, settings: SmootherSettings,
                  sigma: float) -> Track | None:
    from . import ekf

    t_e = float(prev.layout.node_t_s[-1])
    part = arc.slice(t_e, stop_s)
    if part.n < 2:
        return None
    es = filter_settings(settings)
    fm = ekf.filter_model(es, "panels" if prev.model.n_faces else "walk")
    L = fm.layout
    A = _z0_map(prev, t_e)                   # z = (q, ω, k, c, m, faces, field error) at t_e
    z = A @ prev.w_opt
    AS = A @ covariance_root(prev)
    cz = AS @ AS.T
    q, k, c, m = z[:4] / np.linalg.norm(z[:4]), float(z[7]), z[8:11], z[11:14]
    # z -> the filter's error state: θ = T(q) dq, ω, m, ΔB = c / k (k held by the filter), faces
    Bm = np.zeros((L.n_err, len(z)))
    Bm[ekf.TH, 0:4] = _theta_map(q)
    Bm[ekf.W, 4:7] = np.eye(3)
    Bm[ekf.M, 11:14] = np.eye(3)
    Bm[ekf.B, 8:11] = np.eye(3) / k
    Bm[ekf.B, 7] = -c / k ** 2
    if L.faces is not None:
        Bm[L.faces, 14:14 + 3 * prev.model.n_faces] = np.eye(3 * prev.model.n_faces)
    x0, P0 = fm.extend(np.concatenate([q, z[4:7], m, c / k]), np.zeros((ekf.N_ERR, ekf.N_ERR)))
    covered = np.flatnonzero(np.any(Bm != 0.0, axis=1))
    P0[np.ix_(covered, covered)] = (Bm @ cz @ Bm.T)[np.ix_(covered, covered)]
    if L.faces is not None:
        x0[L.nominal(L.faces)] = np.asarray(prev.d_faces, float).ravel()
    if L.mdot is not None and prev.model.dipole != "none" and len(prev.model.dipole_knots_s) > 1:
        tk = prev.model.dipole_knots_s
        x0[L.nominal(L.mdot)] = (prev.m_knots[-1] - prev.m_knots[-2]) / (tk[-1] - tk[-2])
    if part.t_s[0] > t_e + 1e-9:                                # a gap after the node: carry the state over
        x0[:7] = nodes_from_track(Track(np.array([t_e]), x0[None, :7], m[None], c[None]),
                                  part.t_s[:1], arc, inertia, settings.max_step_s)[0]
    hist = ekf.filter_forward(part, inertia, fm, k, x0, 0.5 * (P0 + P0.T), sigma, ekf.step_grid(part, es.max_step_s),
                              covariances=False)
    xf = hist.x_filt
    if not np.all(np.isfinite(xf)):
        return None
    return Track(t_s=part.t_s, x=xf[:, :7], m=xf[:, 7:10], c=k * xf[:, 10:13])


def filter_settings(settings: SmootherSettings):
    """The filter's settings with the smoother's process noise (its random walks, faces and torque)."""
    from .settings import EkfSettings

    return EkfSettings(sigma_torque_Nm=settings.sigma_torque_Nm,
                       sigma_dipole_Am2=settings.sigma_dipole_Am2, sigma_bias_nT=settings.sigma_bias_nT,
                       panel_normals_body=settings.panel_normals_body, sigma_panel_Am2=settings.sigma_panel_Am2,
                       panels_sigma_dipole_Am2=settings.panels_sigma_dipole_Am2,
                       panels_sigma_dipole_accel=settings.panels_sigma_dipole_accel)


def choose_panels(arc: Arc, inertia: dyn.Inertia, settings: SmootherSettings, sd) -> tuple[SmootherSettings, dict]:
    """Resolve ``panels = "auto"``: the faces when the filter with them explains the readings better.

    The filter's log-likelihood of its innovations (prediction-error
    decomposition) is the evidence of each state-space model, priors and all,
    where a chi-square of the smoother's fit would favour the more flexible
    one; the smoother then computes the MAP estimate of the chosen model.  The
    walk and panels filters run with the smoother's densities (and the same
    reading sigma) from one start, the likeliest of the DE seed and the
    filter's blind roll hypotheses (a seed in a wrong basin made both filters
    diverge), as the filter's own model bank compares them.
    """
    from . import ekf

    es = filter_settings(settings)
    t0 = time.perf_counter()
    scale = ekf.calibrate_scale(arc)[0]      # as `smoother run --method ekf`: its offsets start the blind rolls
    est = ekf.run_ekf(arc, inertia, es, scale, seed=sd, models=("walk", "panels"))
    ll = {kind: float(v) for kind, v in est.stats["model_log_likelihood"].items()}
    use = ll["panels"] > ll["walk"]
    record = {"chosen": "panels" if use else "walk", "log_likelihood": ll, "wall_s": time.perf_counter() - t0}
    return dataclasses.replace(settings, panels="on" if use else "off"), record


class PanelsChoice:
    """``panels = "auto"`` resolved by `choose_panels` on first need, once per arc.

    The filter bank's two runs cost ~2.6 s on a 1-h arc; an arc whose
    continuation stays with the rigid model (no random walks, no faces) to
    the end never needs them.  Called with settings, returns them with
    ``panels`` resolved ("on"/"off"); ``record`` is the choice's record (None
    until made); the choice's event is appended to ``events``.  ``seed`` is
    the DE search the filters start from (the latest one when re-seeded).
    """

    def __init__(self, arc: Arc, inertia: dyn.Inertia, seed, events: list):
        self.arc, self.inertia, self.seed, self.events = arc, inertia, seed, events
        self.record: dict | None = None

    def __call__(self, settings: SmootherSettings) -> SmootherSettings:
        if settings.panels != "auto":
            return settings
        if self.record is None:
            _, self.record = choose_panels(self.arc, self.inertia, settings, self.seed)
            ll = self.record["log_likelihood"]
            self.events.append(f"process model by the filter bank's innovation likelihood: "
                               f"{self.record['chosen']} (log-likelihood panels {ll['panels']:.1f}, "
                               f"walk {ll['walk']:.1f})")
        return dataclasses.replace(settings, panels="on" if self.record["chosen"] == "panels" else "off")


def rigid_settings(settings: SmootherSettings) -> SmootherSettings:
    """The rigid model: constant bias, no process torque, dipole knots every ``rigid_dipole_knot_s``."""
    return dataclasses.replace(settings, bias="constant", sigma_torque_Nm=0.0,
                               dipole_knot_s=settings.rigid_dipole_knot_s)


def _rigid_refuted(stages: list[dict]) -> dict | None:
    """The last rigid continuation stage when it converged to a fit that was not white noise, else None.

    None too when the final stage itself is rigid: the continuation stayed with the rigid model (an
    early stage can be short of white and a later one white again: global-convergence draw 33).
    """
    rigid = [st for st in stages if st.get("model") == "rigid"]
    if not rigid or rigid[-1] is stages[-1]:
        return None
    st = rigid[-1]
    n = st.get("n_readings")
    if n and st["success"] and st["chi2_robust"] > white_limit(n):
        return {"length_s": st["length_s"], "chi2_robust": st["chi2_robust"], "limit": white_limit(n)}
    return None


def white_limit(n: int) -> float:
    """Largest robust chi2/n of n readings that still passes for white noise: 1 + 4 sqrt(2/n)."""
    return 1.0 + 4.0 * np.sqrt(2.0 / max(n, 1))


def is_rigid(sol: Solution, settings: SmootherSettings, t1_s: float) -> bool:
    """Whether a solution over an arc ending at ``t1_s`` is of the rigid model (`rigid_settings`): no process
    torque, one bias, no more dipole knots than the rigid spacing gives."""
    n_rigid = len(knot_times(float(sol.layout.node_t_s[0]), t1_s, rigid_settings(settings).dipole_knot_s))
    return not (sol.model.torque or len(sol.model.bias_knots_s) > 1
                or (sol.model.dipole == "linear" and len(sol.model.dipole_knots_s) > n_rigid))


def _rigid_check(answer: Answer, search: Search, settings: SmootherSettings) -> tuple[Answer, dict]:
    """Refit with the rigid model from the flexible fit of the answer; keep it when it passes two tests.

    The random walks of bias and dipole and the process torque cost accuracy
    when nothing in the readings needs them (measured on a model-consistent
    1-h arc: 0.057 deg RMS against 0.014 deg rigid).  The rigid fit is kept
    when (1) its robust chi2/n is within 4 sqrt(2/n) of 1 (a goodness-of-fit
    test of the simpler model) and (2) it does not lose to the flexible fit by
    `fit_score`, Akaike's criterion with the effective parameters, which charges
    the walks for the freedom they use (a contest of chi-squares alone the
    flexible model always wins).  (1) alone let a white rigid fit through that
    the readings contradict: a 600-s point of the flare-sensitivity sweep (a
    ±50 % dipole and the face currents) was kept rigid at robust chi2/n 0.992,
    2.6-2.8 deg RMS off with a 0.2-0.35-deg sigma, where the walks fit 0.845 for
    18 more effective parameters (scores 603 against 656), 0.46 deg off with a
    0.80-deg sigma; on model-consistent 1-h arcs the rigid fit wins (3660
    against 3767).

    An arc whose continuation stayed rigid and white to the end (``sol`` rigid)
    is kept without test (2): it has no flexible fit, and solving one from it
    cost 25-40 s more per model-consistent 1-h arc on one thread (the
    global-convergence sweep 3x slower, every rigid answer kept).  Returns the kept answer (the rigid refit
    standing for the attempt it was made from) and the record.
    """
    sol, chi2r = answer.solution, answer.chi2_robust
    arc, sigma = search.arc, search.sigma
    limit = white_limit(int(np.sum(sol.layout.reading >= 0)))
    out = {"flexible_chi2_robust": chi2r, "limit": limit, "chosen": "flexible"}
    rs = rigid_settings(settings)
    t0, t1 = float(sol.layout.node_t_s[0]), float(arc.t_s[-1])
    if is_rigid(sol, settings, t1):     # already the rigid model (a continuation that stayed white to the end)
        out["chosen"] = "rigid"
        out["rigid_chi2_robust"] = chi2r
        return answer, out
    dipole = sol.model.dipole
    if dipole == "linear" and (t1 - t0) < 2 * rs.dipole_knot_s:
        dipole = "constant"
    model = make_model(rs, t0, t1, dipole)
    init = initial_from(sol, sol.layout, model, arc, search.inertia, settings.max_step_s)
    # a rigid model that fits converges from the flexible solution in ~10 iterations; one that does not
    # only needs to be seen not to fit
    rs_short = dataclasses.replace(rs, max_iter=min(30, rs.max_iter))
    rigid = solve(arc, search.inertia, rs_short, model, init, sigma, layout=sol.layout)
    r_chi2 = rigid.chi2_robust(sigma)
    out.update(rigid_chi2_robust=r_chi2, rigid_status=rigid.status, rigid_iterations=rigid.iterations,
               rigid_solve_s=rigid.solve_s)
    if not (rigid.success and r_chi2 <= limit):
        return answer, out
    out.update(rigid_score=fit_score(rigid, sigma), flexible_score=fit_score(sol, sigma))
    if out["flexible_score"] < out["rigid_score"]:
        return answer, out
    out["chosen"] = "rigid"
    return Answer(rigid, r_chi2, answer.attempt), out


def reading_sigma(arc: Arc) -> tuple[float, str]:
    """The reading noise to weight by: the case's, or estimated from the data's high-frequency part."""
    from .arc import noise_sigma_from_data

    if arc.sigma is not None:
        if arc.sigma_stated is not None:
            return float(arc.sigma), "estimated from the data's 4th-8th differences (the case's was below them)"
        return float(arc.sigma), "case"
    if arc.sigma_white is not None:
        return noise_sigma_from_data(arc), "estimated beside the timing jitter from the data's 6th differences"
    return noise_sigma_from_data(arc), "estimated from the data's 4th-8th differences"


def finish(found: Found, arc: Arc, sigma: float, method: str = "smoother", correlation_s: float = 0.0) -> Estimate:
    """The `Estimate` of a found solution, with its trust status and post-fit noise level; ``correlation_s``
    the ``residual_correlation_s`` of its covariances (`covariance.to_estimate`)."""
    sol = found.solution
    status = sol.status if found.accepted else f"rejected ({sol.status}, robust chi2/n = {found.chi2_robust:.3g})"
    amb = found.stats.get("ambiguity")
    if found.accepted and amb:
        # not a confident answer: say so where a reader looks first (params.json's status, the report's table)
        status += f" (ambiguous: another white fit {amb['rms_deg']:.3g} deg RMS away)"
    if not np.all(np.isfinite(sol.w_opt)):
        raise SmootherError(f"no usable solution: every start ended {status}; "
                            + "; ".join(found.stats.get("events", [])[-2:]))
    est = to_estimate(sol, arc, sigma, method, dict(found.stats), correlation_s,
                      extra_root=sensing.consider_root(sol, arc))     # the sensing matrix's own uncertainty
    est.success = bool(found.accepted and sol.success)
    est.status = status
    est.stats["sigma_post_fit"] = float(np.sqrt(np.mean(np.minimum(est.residual ** 2, (5 * sigma) ** 2))))
    return est


#: The field error's level is raised (`adapt_field_error`) when one EM step from the answer exceeds the case's
#: level by this factor, and to at most `FIELD_LEVEL_MAX` times it.
FIELD_LEVEL_TRIGGER = 1.2


FIELD_LEVEL_MAX = 3.0


def field_error_level(sol: Solution) -> float:
    """One EM step of the field error's RMS magnitude from a solution, nT: sqrt of the mean over its knots of
    |f̂|² + tr P_f (the posterior's second moment), P_f from the covariance at the solution."""
    iF = sol.problem.index["F"]
    R = covariance_root(sol)[iF] * FE_SCALE_NT                     # rows knot-major: (f0x, f0y, f0z, f1x, ...)
    tr = np.sum(R * R, axis=1).reshape(-1, 3).sum(axis=1)
    return float(np.sqrt(np.mean(np.sum(np.asarray(sol.f_knots) ** 2, axis=1) + tr)))


def resolve_with_priors(sol: Solution, scale: dict, sigma: float) -> Solution:
    """Solve ``sol``'s problem again from ``sol`` with some prior sigmas scaled (parameter name -> factor)."""
    prob = sol.problem
    p = np.array(sol.p_val, dtype=float)
    for name, factor in scale.items():
        p[_p_slice(prob, name)] *= factor
    w0 = np.array(prob.expand_fn(sol.w_opt, p)).ravel()
    return _run_solver(prob, w0, p, sol.layout, sol.model, sol.k_ref, sigma)


def adapts_field_level(sol: Solution, settings: SmootherSettings, accepted: bool) -> bool:
    """Whether an answer's field-error level is adapted: accepted, the setting on, and a field error estimated."""
    return bool(accepted and settings.adapt_field_error and settings.field_error_nT > 0 and sol.model.n_field)


def raise_field_level(sol: Solution, settings: SmootherSettings, sigma: float) -> tuple:
    """One EM step of the field error's level from an accepted answer, and the re-solve it may call for.

    Returns (the re-solved answer, or None where the level stays or the re-solve is not kept; the record,
    whose ``raised_to_nT`` is the new level when the answer is re-solved; the event line, or None).
    `adapt_field_error` has the reasoning.
    """
    level0 = settings.field_error_nT
    step = field_error_level(sol)
    record = {"level_nT": level0, "em_step_nT": step}
    if step <= FIELD_LEVEL_TRIGGER * level0:
        return None, record, None
    level = min(step, FIELD_LEVEL_MAX * level0)
    r = level / level0
    alt = resolve_with_priors(sol, {"prior_f0": r, "prior_f": r}, sigma)
    alt_chi2 = alt.chi2_robust(sigma)
    record.update(raised_to_nT=level, status=alt.status, iterations=alt.iterations, chi2_robust=alt_chi2,
                  solve_s=alt.solve_s)
    if alt.success and alt_chi2 <= settings.chi2_accept:
        return alt, record, (f"field error's level raised from {level0:g} to {level:.3g} nT (one EM step "
                                    f"from the answer: {step:.3g} nT), re-solved: robust chi2/n {alt_chi2:.4g}")
    return None, record, f"field error's level not raised: the re-solve at {level:.3g} nT ended {alt.status}"


def field_level_warning(record: dict | None) -> str | None:
    """The warning of an answer whose EM step asks for more field error than `FIELD_LEVEL_MAX` allows, else None.

    Right answers' steps stayed within 1.5x of the prior (28-43 nT from 30 on eight arcs under 3-53 nT of
    unmodelled field, docs/design/smoother.md); a 6-h arc of a 4U (J_z 0.018 kg m², 3 deg/s, all axes, 58 nT)
    stepped to 213 nT from a first window that was right for 40 min, then 100-180 deg off for 30 min about the
    field and right again, at robust chi2/n 1.62 with a 0.28-deg sigma: the field states absorbed the misfit
    of the part that slid (the light spacecraft's process model lets it: docs/design/smoother.md).
    """
    if not record or record.get("em_step_nT", 0.0) <= FIELD_LEVEL_MAX * record["level_nT"]:
        return None
    return (f"the answer asks for {record['em_step_nT']:.3g} nT RMS of field the IGRF misses, more than "
            f"{FIELD_LEVEL_MAX:g}x the case's {record['level_nT']:g} nT: a field that disturbed is rare (a storm, "
            f"auroral currents); more often part of the fit has left the truth's basin and the field states "
            f"absorb its misfit, so the sigma may be far too small")


def adapt_field_error(found: Found, settings: SmootherSettings, sigma: float) -> Found:
    """Raise the field error's level to what the answer says it is, where the readings resolve it.

    The case's level (``field_error_nT``) is the prior's RMS; where the spacecraft turns fast enough to tell a
    field fixed in GCRF from body-fixed errors the posterior resolves it, and one EM step
    (`field_error_level`) tells a larger one (a fast 12U under 52 nT: 41 nT from the 30-nT prior, and re-solved
    at 52: 0.069 -> 0.060 deg RMS, NEES 6.2 -> 2.4); where it does not, the posterior stays at the prior (the
    flare case 30.7 nT, slow arcs under 3-53 nT: 28-30) and nothing changes.  Raised only, by one step, to at
    most `FIELD_LEVEL_MAX` times the case's level: where the model misses something else (a rigid answer
    against a 46 % dipole variation) the field states absorb it and the step inflates the level (6 nT true,
    38 stepped), which widens the sigma the way it should (NEES 18.5 -> 14.2) at a small cost (0.300 ->
    0.308 deg).  docs/design/smoother.md has the measurements.  Windows do the same on their first window
    and keep the level for the rest (`windows.adapt_window_field_level`).
    """
    if not adapts_field_level(found.solution, settings, found.accepted):
        return found
    alt, record, event = raise_field_level(found.solution, settings, sigma)
    events = list(found.stats.get("events", [])) + ([event] if event else [])
    stats = dict(found.stats, field_error_level=record, events=events,
                 solve_s=found.stats.get("solve_s", 0.0) + record.get("solve_s", 0.0))
    warning = field_level_warning(record)
    if warning is not None:
        stats["warnings"] = list(stats.get("warnings", [])) + [warning]
    return _adopted(found, alt, record.get("chi2_robust"), stats)


def _adopted(found: Found, alt: Solution | None, alt_chi2: float | None, stats: dict) -> Found:
    """``found`` with ``stats``, and with ``alt`` (robust chi2/n ``alt_chi2``) as its answer where a re-solve
    at a raised level is kept: its iterations and fit are then the run's (its time is in ``stats`` already)."""
    if alt is None:
        return dataclasses.replace(found, stats=stats)
    stats = dict(stats, chi2_robust=alt_chi2, chi2_per_reading=alt.chi2, iterations=alt.iterations)
    return dataclasses.replace(found, solution=alt, chi2_robust=alt_chi2, stats=stats)


#: The process torque's density is raised (`adapt_torque_level`) by these factors of the case's in turn, each
#: kept while the answer's Laplace evidence (`log_evidence`) rises by at least `TORQUE_EVIDENCE_MIN`.
TORQUE_FACTORS = (10 ** 0.5, 10.0, 10 ** 1.5)


#: A raised torque density is kept when it raises the log evidence by this much: a Bayes factor of e^10.
#: Measured gains at √10 (docs/design/smoother.md): +55 to +147 where the true torque's low-frequency density
#: sigma sqrt(2 tau) was 5-12x the prior's (4e-8 to 1e-7 N m over 300 s), -25 to -84 where it was 3.7x or less
#: (3e-8 N m and below: the evidence then prefers the case's density or a lower one).
TORQUE_EVIDENCE_MIN = 10.0


def log_evidence(sol: Solution) -> float:
    """The Laplace approximation of log p(readings | the priors' levels), up to a constant they do not change:
    -cost - log det(N)/2, N the Gauss-Newton information in the free unknowns (`covariance.linearisation`: the
    first state, k, offsets, dipole, torques, ... with the nodes eliminated by the dynamics).  The torque's prior
    is on unknowns scaled by its sigma (a torque is ``prior_tau`` times a unit unknown), so its level changes the
    cost and N and not the prior's own normalisation, and the evidences of two levels compare as they are.  The
    offsets' and the dipole's walks are priors on differences of unknowns of fixed scale: a level scaled by f
    changes their normalisation by -n ln f (n the differences), which this leaves out (docs/design/smoother.md,
    the bias walk's row).  -inf where N is not positive definite."""
    sign, logdet = np.linalg.slogdet(linearisation(sol)["N"])
    return float(-sol.cost - 0.5 * logdet) if sign > 0 else -np.inf


def adapts_torque_level(sol: Solution, settings: SmootherSettings, accepted: bool) -> bool:
    """Whether an answer's torque density is adapted: accepted, the setting on, and a process torque in it."""
    return bool(accepted and settings.adapt_torque and sol.model.torque)


def raise_torque_level(sol: Solution, settings: SmootherSettings, sigma: float) -> tuple:
    """The process torque's density raised while the readings' evidence says so, from an accepted answer.

    Returns (the re-solved answer, or None where the density stays; the record, whose ``raised_to_Nm`` is the
    new density when the answer is re-solved; the event line, or None).  `adapt_torque_level` has the reasoning.
    """
    t0 = time.perf_counter()
    level0 = settings.sigma_torque_Nm
    best, best_f = sol, 1.0
    best_ev = ev0 = log_evidence(sol)
    tried = []
    for f in TORQUE_FACTORS:
        alt = resolve_with_priors(best, {"prior_tau": f / best_f}, sigma)
        chi2 = alt.chi2_robust(sigma)
        fits = bool(alt.success and np.all(np.isfinite(alt.w_opt)) and chi2 <= settings.chi2_accept)
        ev = log_evidence(alt) if fits else -np.inf
        tried.append({"density_Nm": f * level0, "status": alt.status, "iterations": alt.iterations,
                      "chi2_robust": chi2, "log_evidence_gain": ev - ev0})
        if ev < best_ev + TORQUE_EVIDENCE_MIN:
            break
        best, best_f, best_ev = alt, f, ev
    record = {"density_Nm": level0, "tried": tried, "solve_s": time.perf_counter() - t0}
    if best is sol:
        return None, record, None
    record.update(raised_to_Nm=best_f * level0, chi2_robust=best.chi2_robust(sigma), iterations=best.iterations)
    return best, record, (f"process torque's density raised from {level0:g} to {best_f * level0:.3g} N m/sqrt(Hz) "
                          f"(the readings' Laplace evidence up by {best_ev - ev0:.3g}), re-solved: robust chi2/n "
                          f"{record['chi2_robust']:.4g}")


def adapt_torque_level(found: Found, settings: SmootherSettings, sigma: float) -> Found:
    """Raise the process torque's density where the readings' evidence asks for more.

    The case's density (``sigma_torque_Nm``, 2e-7 N m/sqrt(Hz)) holds a ~1e-8 N m disturbance; a torque several
    times larger (a lower orbit, a larger area or lever arm, a solar maximum) makes the answer wrong by more
    than its sigma says (flare-like 1-h arcs under a true 1e-7 N m torque: 1.1-2.1 deg RMS at NEES 11-20).
    One EM step does not see it (the step's factor 1.16-1.18 there, 0.98-1.0 below: a constant torque per
    shooting interval is barely resolved, so its posterior stays near its prior), but the evidence does: the
    arc re-solved from the answer at the density raised by each of `TORQUE_FACTORS` in turn, each kept while
    its Laplace evidence (`log_evidence`) rises by `TORQUE_EVIDENCE_MIN` and it fits within ``chi2_accept``.
    Raised only: on right answers under a smaller torque the evidence prefers a lower density still, and a
    lower one costs accuracy (the flare case 0.268 -> 0.352 deg at 0.3x).  docs/design/smoother.md has the
    measurements.  Windows do the same on their first window and keep the density for the rest
    (`windows.adapt_window_torque_level`).
    """
    if not adapts_torque_level(found.solution, settings, found.accepted):
        return found
    alt, record, event = raise_torque_level(found.solution, settings, sigma)
    events = list(found.stats.get("events", [])) + ([event] if event else [])
    stats = dict(found.stats, torque_level=record, events=events,
                 solve_s=found.stats.get("solve_s", 0.0) + record["solve_s"])
    return _adopted(found, alt, record.get("chi2_robust"), stats)


def adapt_sensing(found: Found, arc: Arc, settings: SmootherSettings, sigma: float) -> Found:
    """Calibrate the sensing axes (per-axis gains, non-orthogonality: `sensing`) where the readings ask for it.

    Tried on an accepted answer, and on a refused one whose robust chi2/n is within `SENSING_REFUSED_MAX`
    times ``chi2_accept`` (a misalignment of 1 deg was refused at 2.49 against 2.0); a calibrated fit is
    kept when it is within ``chi2_accept``, and a refused answer so calibrated is accepted.  `sensing` has
    the reasoning, docs/design/smoother.md the measurements.
    """
    tried = found.calibrated or sensing_calibration(found.solution, found.chi2_robust, found.accepted, arc,
                                                     settings, sigma)
    if tried is None:
        return found
    alt, record = tried
    events = list(found.stats.get("events", []))
    stats = dict(found.stats, sensing=record)
    if alt is None:
        if "delta" in record or "why" in record:
            events.append(f"sensing axes not calibrated (score {record['score']:.4g}): {record.get('why', '')}")
        return dataclasses.replace(found, stats=dict(stats, events=events))
    events.append(sensing_event(record, found.accepted))
    stats = dict(stats, events=events, solve_s=stats.get("solve_s", 0.0) + record["solve_s"])
    found = dataclasses.replace(found, accepted=True)
    return _adopted(found, alt, record["chi2_robust"], stats)


def faces_refit(sol: Solution, arc: Arc, inertia: dyn.Inertia, settings: SmootherSettings,
                sigma: float) -> tuple[Solution | None, dict]:
    """The faces model fitted from the walk's answer ``sol`` on ``arc``; returned where it fits better.

    The process model is chosen before the sensing axes are calibrated (`choose_panels`, `_faces_check`), so
    under a sensing error both candidates fit readings the one-k model cannot follow and the choice is made on
    that misfit: a 3-h flare-spec arc with 1 % gains and 0.5 deg tilts chose the walk (the bank's likelihood
    -11449 against -13886 for the faces, the faces check's scores 7971 against 8601) and ended 0.68 deg RMS
    once calibrated, where the faces model, calibrated alike, gives 0.233 (0.239 without the sensing error).
    So once T is adopted the faces model is fitted again, warm from the calibrated walk's answer with the same
    knots and layout, and kept where `fit_score` prefers it within ``chi2_accept``, the `_faces_check` rule.
    Returns (the faces' fit or None, the record).
    """
    fs = dataclasses.replace(settings, panels="on")
    model = dataclasses.replace(sol.model, normals=panel_normals(fs))
    init = initial_from(sol, sol.layout, model, arc, inertia, settings.max_step_s)
    alt = solve(arc, inertia, fs, model, init, sigma, layout=sol.layout)
    alt_chi2 = alt.chi2_robust(sigma)
    record = _faces_against_walk(sol, sol.chi2_robust(sigma), alt, alt_chi2, bool(np.all(np.isfinite(alt.w_opt))),
                                 settings, sigma, iterations=alt.iterations, solve_s=alt.solve_s)
    return (alt if record["chosen"] == "panels" else None), record


def refits_faces(sol: Solution, resolved: SmootherSettings, calibrated: bool, t1_s: float) -> bool:
    """Whether `faces_refit` is tried where the case's ``panels`` is "auto": the sensing axes calibrated, the
    choice (``resolved``, the run's settings) the walk, and the answer not the rigid model (whose fit, white,
    needs neither process model)."""
    return bool(calibrated and resolved.panels != "on" and not is_rigid(sol, resolved, t1_s))


def faces_refit_event(record: dict) -> str:
    """The event line of `faces_refit`."""
    if record["chosen"] == "panels":
        return (f"process model after the sensing calibration: panels (score {record['panels_score']:.1f} "
                f"against the walk's {record['walk_score']:.1f}: the walk was chosen on readings the one-k "
                f"model could not follow)")
    return (f"process model after the sensing calibration: walk kept (score {record['walk_score']:.1f} against "
            f"the panels' {record['panels_score']:.1f}" + (f"; {record['why']}" if "why" in record else "") + ")")


def adapt_faces(found: Found, arc: Arc, inertia: dyn.Inertia, settings: SmootherSettings, sigma: float) -> Found:
    """The process model chosen again once the sensing axes are calibrated (`faces_refit`); ``arc`` carries T."""
    resolved = dataclasses.replace(settings, panels=found.stats.get("panels", settings.panels))
    if not (found.accepted and settings.panels == "auto" and refits_faces(
            found.solution, resolved, bool(found.stats.get("sensing", {}).get("adopted")), float(arc.t_s[-1]))):
        return found
    alt, record = faces_refit(found.solution, arc, inertia, resolved, sigma)
    events = list(found.stats.get("events", [])) + [faces_refit_event(record)]
    stats = dict(found.stats, faces_after_sensing=record, events=events,
                 solve_s=found.stats.get("solve_s", 0.0) + record["solve_s"])
    if alt is not None:
        stats["panels"] = "on"
    return _adopted(found, alt, record.get("panels_chi2_robust"), stats)


def sensing_event(record: dict, accepted_before: bool) -> str:
    """The event line of a calibration of the sensing axes (`adapt_sensing`, `windows.adapt_window_sensing`)."""
    d = sensing.describe(record["matrix"])
    return (f"sensing axes calibrated (the readings' score {record['score']:.4g} > {record['score_min']:g} for one "
            f"k along the body axes): gains " + "/".join(f"{g:.5g}" for g in d["gains"]) + " of k, tilts "
            + "/".join(f"{a:.3g}" for a in d["tilt_deg"]) + " deg, non-orthogonality "
            + ", ".join(f"{k} {v:+.3g}" for k, v in d["non_orthogonality_deg"].items())
            + f" deg; re-solved {len(record['steps'])}x: robust chi2/n {record['chi2_robust']:.4g}"
            + ("" if accepted_before else " (the answer refused before it, now accepted)"))


def sensing_calibration(sol: Solution, chi2r: float, accepted: bool, arc: Arc, settings: SmootherSettings,
                        sigma: float) -> tuple | None:
    """`sensing.calibrate` of an answer (robust chi2/n ``chi2r``) where it is tried: the setting on, the
    solution finite, and the answer accepted or refused within `SENSING_REFUSED_MAX` times ``chi2_accept``;
    None where it is not tried.  The one rule of `adapt_sensing`, `find_solution`'s refusals and
    `windows.adapt_window_sensing`."""
    if settings.sensing == "off" or not np.all(np.isfinite(sol.w_opt)) or not (
            accepted or chi2r <= SENSING_REFUSED_MAX * settings.chi2_accept):
        return None
    return sensing.calibrate(sol, arc, sigma, settings.chi2_accept, robust=settings.robust == "huber")


#: A refused answer is still calibrated (`adapt_sensing`) when its robust chi2/n is within this factor of
#: ``chi2_accept``: a sensing error the one-k model cannot follow raises it (1 deg of misalignment: 2.49).
SENSING_REFUSED_MAX = 2.0


def smooth(arc: Arc, inertia: dyn.Inertia, settings: SmootherSettings, seed_settings, progress=None) -> Estimate:
    """Reconstruct one arc with no initial guess (`find_solution`, `adapt_sensing` and where it calibrates
    `adapt_faces`, `adapt_field_error`, `adapt_torque_level`); ``success`` False when none was accepted."""
    t_all = time.perf_counter()
    sigma, source = reading_sigma(arc)
    found = find_solution(arc, inertia, settings, seed_settings, sigma, progress=progress)
    found = adapt_sensing(found, arc, settings, sigma)
    if found.stats.get("sensing", {}).get("adopted"):       # the readings' model from here on is T's
        arc = sensing.calibrated_arc(arc, found.stats["sensing"])
        found = adapt_faces(found, arc, inertia, settings, sigma)
    found = adapt_field_error(found, settings, sigma)
    found = adapt_torque_level(found, settings, sigma)
    est = finish(found, arc, sigma, correlation_s=settings.residual_correlation_s)
    est.stats["sigma_meas_source"] = source
    est.stats["wall_s"] = time.perf_counter() - t_all
    return est
