"""The commissioning run before the first step of every `rig run` (and `rig devices --check`):
a rest window with the drive off, then a short low-level probe, the model run for it, and the
checks of rig/run/commissioning.py judged on both. Every sample goes through the runner's poll
(the safety monitor checks it as in a step); the probe ends in the safe state.

The probe: 200 Hz (within the limits' frequency range), 3 V peak to peak at the coil (the
generator's setting divided by the amplifier's gain, at most half the limits' drive), biased by
half of it; run for PROBE_S, judged over its last JUDGE_S (the start-up transient left out).
Before it is driven, the model predicts its peaks: above 80 % of a pressure or current limit the
probe's amplitude is halved (up to three times), so that the probe stays within every limit.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from drivers.bench.riglike import RigLike
from rig.run import commissioning as cm
from rig.run import probe_checks as pc
from rig.run.acquisition import Acquisition
from rig.run.drive import RAMP_MIN_VPP, WAIT_SLACK_S, Drive
from rig.protocol.limits import LimitsInForce

__all__ = ["Commissioning", "CommissioningResult", "REST_S", "PROBE_S", "JUDGE_S"]

REST_S = 0.4  # drive off, judged over its last 0.3 s
PROBE_S = 0.6
JUDGE_S = 0.3
PROBE_F_HZ = 200.0
PROBE_COIL_VPP = 3.0
WAIT_S = 30.0  # wall seconds beyond the rig time waited for (a budget, not a measurement)

#: the low side's rest pressure below which the probe is not driven [A] (an accumulator not
#: charged: the pump would draw its inlet towards vapour pressure)
MIN_ACCUMULATOR_PA = 0.1e6


def _uncharged(acc_pa: float) -> cm.Check:
    detail = (
        f"the low side reads {acc_pa / 1e6:.3f} MPa at rest, below the "
        f"{MIN_ACCUMULATOR_PA / 1e6:g} MPa the probe needs: charge the accumulator before the run "
        "(the probe pumps into it)"
    )
    causes = "the accumulator not charged, or every transmitter's zero or unit wrong"
    return cm.Check(
        "rest_pressure",
        "accumulator (p_acc)",
        False,
        acc_pa,
        MIN_ACCUMULATOR_PA,
        0.0,
        "Pa",
        detail,
        causes,
        "p_acc",
    )


#: measured channel -> the model's signal predicted for it
MODEL_OF = {
    "p_ch": "p_ch",
    "p_h": "p_h",
    "p_l": "p_l",
    "p_acc": "p_acc",
    "x_L": "x_L",
    "v_L": "v_L",
    "i_coil": "i",
}


@dataclass
class CommissioningResult:
    checks: list[cm.Check] = field(default_factory=list)
    effects: dict[str, str] = field(default_factory=dict)  # check name -> refuse | warn | off
    refusal: cm.Check | None = None  # the failed check (effect refuse) that refuses the run
    warnings: list[cm.Check] = field(default_factory=list)
    probe: dict[str, float] | None = None
    samples: dict[tuple[str, str, str], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    rest_zero: dict[str, float] = field(default_factory=dict)  # rest mean per channel
    notes: list[str] = field(default_factory=list)  # what the operator is told (a probe not judged)

    def rows(self) -> list[dict[str, object]]:
        out: list[dict[str, object]] = []
        for c in self.checks:
            out.append(
                {
                    "check": c.name,
                    "instrument": c.instrument,
                    "result": "pass" if c.ok else "fail",
                    "effect": self.effects.get(c.name, "refuse"),
                    "channel": c.channel,
                    "measured": c.measured,
                    "expected": c.expected,
                    "tolerance": c.tolerance,
                    "units": c.units,
                    "detail": c.detail,
                }
            )
        for name, eff in self.effects.items():
            if eff == "off":
                out.append(
                    {
                        "check": name,
                        "result": "off",
                        "effect": "off",
                        "detail": "turned off in the rig file (checks.%s)" % name,
                    }
                )
        return out


def tolerances_of(rig: RigLike) -> cm.Tolerances:
    spans = {}
    for ch in cm.PRESSURES:
        r = rig.config.range_pa_of(ch)
        if r is not None:
            spans[ch] = r[1] - r[0]
    return cm.Tolerances(span_pa=spans, can_period_s=1.0 / float(rig.config.can.sync_hz))


def probe_drive(limits: LimitsInForce, gain: float) -> tuple[float, float, float]:
    """(frequency Hz, generator Vpp, offset V) of the probe, before the model's limit check."""
    f = min(max(PROBE_F_HZ, limits.min_frequency_hz), limits.max_frequency_hz)
    vpp = min(PROBE_COIL_VPP / gain, 0.5 * limits.max_vpp_v, limits.max_output_v)
    return f, vpp, vpp / 2


class Commissioning:
    """Runs the rest window and the probe on the runner's rig (poll(): the runner's poll, every
    sample checked; verify(): the rig's faults read now, a fault raised as the runner's trip;
    note(line): what the operator is told meanwhile, e.g. a probe not judged).

    On a virtual clock rig time passes only while the data are waited for (the model's
    prediction of the probe takes no rig time, however long a busy machine takes for it)."""

    def __init__(
        self,
        rig: RigLike,
        drive: Drive,
        acq: Acquisition,
        limits: LimitsInForce,
        area_m2: float,
        params_text: str,
        poll: Callable[[], int],
        poll_s: float,
        verify: Callable[[], None],
        note: Callable[[str], None] = lambda line: None,
    ) -> None:
        self.rig, self.drive, self.acq, self.limits = rig, drive, acq, limits
        self.area_m2, self.params_text = area_m2, params_text
        self.poll, self.poll_s, self.verify, self.on_note = poll, poll_s, verify, note
        self.notes: list[str] = []  # every note said, for the result (rig devices --check)
        self.tol = tolerances_of(rig)
        self.t_rest = 0.0

    # ------------------------------------------------------------------ data
    def _now(self) -> float:
        return float(self.rig.clock.now())

    def _wait_data(self, T: float) -> None:
        """Poll until every channel's data reach rig time T (the flow meter too). In a run the
        safety monitor trips a silent sensor first; outside one (`rig devices --check`) a rig
        whose data stop is an error after a generous WAIT_S of wall time."""
        deadline = time.monotonic() + WAIT_S + max(T - self._now(), 0.0)
        with self.drive.passing(T + WAIT_SLACK_S):
            while True:
                self.poll()
                if self.acq.reached(T, self._now(), slow=True):
                    return
                if time.monotonic() > deadline:
                    raise RuntimeError(
                        f"the rig's data did not reach rig time {T:.3f} s within {WAIT_S:g} s "
                        f"(now {self._now():.3f} s): a sensor silent?"
                    )
                time.sleep(self.poll_s)

    def _take(self) -> dict[str, cm.Series]:
        """The samples buffered so far, out of the session's buffer (the session gets them
        under /commissioning, not in step 1): channel -> valid (t, value)."""
        out: dict[str, cm.Series] = {}
        for ch, blocks in self.acq.buffer.measured.items():
            if not blocks:
                continue
            t = np.concatenate([b.t_s for b in blocks])
            v = np.concatenate([b.value for b in blocks])
            ok = np.concatenate([b.valid for b in blocks]).astype(bool) & np.isfinite(v)
            out[ch] = (t[ok], v[ok])
        self.acq.buffer.measured = {}
        return out

    # ------------------------------------------------------------------ the model
    def _model(
        self, f: float, vpp: float, off: float, acc_pa: float, load_kg: float
    ) -> dict[str, cm.Series]:
        """The model's probe from drive on (t = 0): measured channel -> (t, value)."""
        from model import Conditions, Model, SineDrive, load_params

        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "parameters.yaml"
            p.write_text(self.params_text)
            params = load_params(p)
        gain = float(self.rig.config.amplifier.gain)
        cond = Conditions(
            frequency_hz=f,
            vpp_v=vpp * gain,
            bias_v=off * gain,
            accumulator_pa=max(acc_pa, 0.0),
            load_kg=load_kg,
        )
        t = np.linspace(0.0, PROBE_S, int(PROBE_S * 2000) + 1)
        r = Model(params).simulate(
            cond, PROBE_S, t_out=t, drive=SineDrive(f, vpp * gain, off * gain)
        )
        return {ch: (t, np.asarray(r[sig], float)) for ch, sig in MODEL_OF.items()}

    def _within_limits(self, model: Mapping[str, cm.Series]) -> bool:
        p = max(float(np.nanmax(model[ch][1])) for ch in cm.PRESSURES)
        i = float(np.nanmax(np.abs(model["i_coil"][1])))
        return p <= 0.8 * self.limits.max_pressure_pa and i <= 0.8 * self.limits.max_coil_current_a

    # ------------------------------------------------------------------ the run
    def run(self, effects: Mapping[str, str]) -> CommissioningResult:
        """The rest window, its checks, then (if none refuses) the probe and its checks."""
        import model

        model.warm_up()  # loaded now (a no-op once loaded), not while the probe is waited for
        res = CommissioningResult(effects=dict(effects), notes=self.notes)
        want = {k for k, e in effects.items() if e != "off"}
        if not want:  # every check off (the rig file): nothing is driven
            return res
        rest = self._rest(res)
        piston_kg = float(model.load_params().m_pist)  # the nominal model's
        lim = self.limits
        checks = cm.rest_checks(rest, self.tol, lim.max_load_kg, self.area_m2, piston_kg)
        res.checks.extend(c for c in checks if c.name in want)
        if self._decide(res) or not want & {"flow", "pressure", "current", "velocity"}:
            return res
        low = [cm.mean_std(rest[ch])[0] for ch in cm.LOW_SIDE if ch in rest]
        acc = float(np.nanmedian(low)) if low else 0.4e6
        if acc < MIN_ACCUMULATOR_PA:  # not driven: the probe pumps into the accumulator
            res.checks.append(_uncharged(acc))
            self._decide(res)
            return res
        load = cm.rest_load_kg(rest, self.area_m2, piston_kg, lim.max_load_kg)
        f, vpp, off = probe_drive(lim, float(self.rig.config.amplifier.gain))
        predicted = self._model(f, vpp, off, acc, load)
        for _ in range(3):
            if self._within_limits(predicted):
                break
            vpp, off = vpp / 2, off / 2
            predicted = self._model(f, vpp, off, acc, load)
        t_on, probe = self._judged_probe(f, vpp, off)
        for ch, s in probe.items():
            res.samples[("probe", "measured", ch)] = s
        shifted = {ch: (t + t_on, v) for ch, (t, v) in predicted.items()}
        for ch, s in shifted.items():
            res.samples[("probe", "model", ch)] = s
        t1 = t_on + PROBE_S
        t0 = t1 - JUDGE_S
        gain = float(self.rig.config.amplifier.gain)
        res.probe = {
            **{"frequency_hz": f, "vpp_v": vpp, "offset_v": off, "gain": gain},
            **{"load_kg": load, "accumulator_pa": acc, "drive_on_s": t_on},
            **{"rest_start_s": self.t_rest, "window_start_s": t0, "window_end_s": t1},
        }
        pr = pc.Probe(probe, shifted, rest, t0, t1, f, self.area_m2)
        res.checks.extend(c for c in pc.probe_checks(pr, self.tol) if c.name in want)
        self._decide(res)
        return res

    def _rest(self, res: CommissioningResult) -> dict[str, cm.Series]:
        """REST_S with the drive off; -> its last 0.3 s (all of it kept in res.samples)."""
        self.t_rest = t_rest = self._now()
        self._wait_data(t_rest + REST_S)
        rest_all = self._take()
        for ch, s in rest_all.items():
            res.samples[("rest", "measured", ch)] = s
        t_from = t_rest + REST_S - 0.3
        rest = {ch: (t[t >= t_from], v[t >= t_from]) for ch, (t, v) in rest_all.items()}
        res.rest_zero = {ch: cm.mean_std(s)[0] for ch, s in rest.items()}
        return rest

    def _judged_probe(self, f: float, vpp: float, off: float) -> tuple[float, dict[str, cm.Series]]:
        """The probe; if a CAN channel's samples cover too little of its judged window (SYNC slots
        skipped by a machine short of CPU: rig/run/window_stats.py), its checks are not judged
        (probe_checks gives none) and the operator is told so, never a sensor blamed for it. It
        is not driven again: each probe moves the piston ~40 mm, and three of them left a served
        run at load too little stroke for its last step; the steps' plausibility checks judge
        what their windows cover."""
        t_on, probe = self._drive_probe(f, vpp, off)
        t1 = t_on + PROBE_S
        thin = pc.thin_channel(pc.Probe(probe, {}, {}, t1 - JUDGE_S, t1, f, 1.0), self.tol)
        if thin is not None:
            ch, got = thin
            self._note(
                f"the commissioning probe was not judged: {ch}'s samples covered "
                f"{100 * got:.0f} % of its {JUDGE_S:g} s window (CAN SYNC slots skipped: this "
                "machine is short of CPU for the rig); the steps' plausibility checks judge what "
                "they cover"
            )
        return t_on, probe

    def _note(self, line: str) -> None:
        self.notes.append(line)
        self.on_note(line)

    def _drive_probe(self, f: float, vpp: float, off: float) -> tuple[float, dict[str, cm.Series]]:
        """On from (almost) zero, the probe's setting, PROBE_S of data, the safe state;
        -> (the rig time the setting was applied, the samples)."""
        if self.rig.simulated:
            self.drive.call("recentre", self.rig.recentre)
        self.drive.apply(f, min(RAMP_MIN_VPP, vpp), 0.0)
        self.drive.call("drive_on", self.rig.drive_on)
        self.drive.on = True
        t_on = self.drive.apply(f, vpp, off)
        try:
            self._wait_data(t_on + PROBE_S)
            # the drive on throughout, or no verdict on the sensors: the amplifier's faults read
            # now, not at its poller's next read (an interlock opened in the probe's last 0.2 s
            # was judged as a position sensor 10 % off); a fault raises the runner's trip
            self.verify()
        finally:
            errs = self.drive.safe_state()
        if errs:
            raise RuntimeError(
                "could not bring the rig to its safe state after the probe: " + "; ".join(errs)
            )
        return t_on, self._take()

    def _decide(self, res: CommissioningResult) -> bool:
        """The refusal (a failed check whose effect is refuse) and the warnings; -> refused."""
        refuse = [c for c in res.checks if not c.ok and res.effects.get(c.name) == "refuse"]
        res.warnings = [c for c in res.checks if not c.ok and res.effects.get(c.name) == "warn"]
        res.refusal = cm.first_failure(refuse)
        return res.refusal is not None


def effects_of(rig: RigLike) -> dict[str, str]:
    return {name: rig.config.check_of(name).commissioning for name in cm.CHECKS}


def check_rig(
    rig: RigLike,
    limits: LimitsInForce,
    *,
    area_m2: float | None = None,
    params_text: str | None = None,
) -> CommissioningResult:
    """The commissioning checks alone, outside a run (`rig devices --check`, the tests): the
    rig's safe state, acquisition started, the checks, the safe state again. Every sample is
    checked against the limits (a Trip raised after the safe state, as in a run)."""
    from rig.run.records import model_facts
    from rig.run.safety import classify, over_limit

    params_text, area = model_facts(params_text, area_m2)
    acq = Acquisition(rig.channels, lambda c: classify(c, limits))

    def on_trip(trip):
        drive.safe_state()
        return trip

    drive = Drive(rig, limits, on_trip)

    def poll() -> int:
        blocks = rig.read_blocks()
        acq.ingest(blocks)
        trip = over_limit(blocks, acq.channel, limits)
        if trip is not None:
            raise on_trip(trip)
        return sum(len(b.t_s) for b in blocks)

    errs = drive.safe_state()
    if errs:
        raise RuntimeError("could not bring the rig to its safe state: " + "; ".join(errs))
    try:
        drive.call("start", rig.start)
        acq.start(float(rig.clock.now()))
        poll_s = 0.01 if rig.clock.virtual else 0.02
        verify = partial(drive.call, "check", partial(rig.check, fresh=True))
        c = Commissioning(rig, drive, acq, limits, area, params_text, poll, poll_s, verify)
        return c.run(effects_of(rig))
    finally:
        drive.safe_state()


def rig_limits(rig: RigLike) -> LimitsInForce:
    """The rig file's own limits (no protocol: `rig devices --check`)."""
    r = rig.config.limits
    return LimitsInForce(
        max_pressure_pa=r.max_pressure_mpa * 1e6,
        max_coil_current_a=r.max_coil_current_a,
        max_vpp_v=r.max_vpp_v,
        min_frequency_hz=r.min_frequency_hz,
        max_frequency_hz=r.max_frequency_hz,
        max_load_kg=r.max_load_kg,
        sensor_timeout_s=r.sensor_timeout_s,
        max_output_v=float(rig.config.generator.max_output_v),
        source={},
    )
