"""The twin's verdict (issue 26): a step whose flow is far outside the model's is flagged on its
line and in the summary, and the session ends completed_model_disagrees (exit 5), not completed."""

from __future__ import annotations

import math

import pytest

from drivers.bench.fake import FakeRig
from drivers.bench.rigfile import Twin
from rig import session as S
from rig.cli.run import _exit_code_of
from rig.cli.stopping import EXIT_MODEL_DISAGREES, EXIT_OK
from rig.protocol import load as P
from rig.protocol.schema import VerdictBand
from rig.protocol.schema import DEFAULT_FLOW_BAND_PCT
from rig.run.verdict import band_of, judge, verdict_word

from .test_suspend import WarningListener, runner, text


def _r(model: float, error: float, complete: float = 1.0) -> dict[str, float]:
    return {"flow_model_lpm": model, "flow_error_lpm": error, "model_complete": complete}


def test_judge_ok_outside_and_not_applicable():
    band = DEFAULT_FLOW_BAND_PCT
    assert verdict_word(judge(_r(1.0, 0.01), band)) == "ok"
    assert verdict_word(judge(_r(1.0, -0.2), band)) == "ok"  # 20 % inside 25 %
    # issue 26: the load left at 0 kg on a 12 kg step, 1.24 L/min measured for 0.22 modelled
    assert verdict_word(judge(_r(0.22, 1.24 - 0.22), band)) == "outside"
    assert verdict_word(judge(_r(1.0, -0.3), band)) == "outside"
    # no twin's result: n/a, never outside
    assert verdict_word(judge(_r(0.22, 1.0, complete=0.0), band)) == "n/a"
    assert verdict_word(judge(_r(math.nan, math.nan, complete=0.0), band)) == "n/a"
    assert verdict_word(judge({}, band)) == "n/a"
    # a blocked load (model 0.001 L/min): the band of 0.02 L/min (0.005 L/min), not of 0.001
    assert verdict_word(judge(_r(0.001, 0.004), band)) == "ok"
    assert verdict_word(judge(_r(0.001, 0.006), band)) == "outside"
    # the verdict not counted (the protocol's null)
    v = judge(_r(0.22, 1.0), None)
    assert verdict_word(v) == "n/a" and math.isnan(v["model_band_pct"])
    assert VerdictBand().flow_error_pct == band


class ModelListener(WarningListener):
    """A listener whose 'twin' gives, per step, (model flow, flow error) in L/min; a step
    missing from `per_step` has no result (model incomplete)."""

    def __init__(self, per_step: dict[int, tuple[float, float]]) -> None:
        super().__init__(lambda i, attempt, k: False)
        self.per_step = per_step

    def step_result(self, step):
        if step.index not in self.per_step:
            return {"flow_model_lpm": math.nan, "model_complete": 0.0}
        model, err = self.per_step[step.index]
        return {
            "flow_model_lpm": model,
            "flow_error_lpm": err,
            "flow_error_pct": 100.0 * err / model,
            "model_complete": 1.0,
        }


def _run(tmp_path, live, residuals: str = "", rig_band: float | None = None):
    lines: list[str] = []
    txt = text() + residuals
    rig = FakeRig()
    rig.config = rig.config.model_copy(update={"twin": Twin(flow_error_band_pct=rig_band)})
    out = runner(tmp_path, txt, rig, live=live, echo=lines.append).run()
    return out, [ln for ln in lines if ln.startswith("[")]


@pytest.mark.parametrize("last", [False, True], ids=["first-step", "last-step"])
def test_a_step_outside_the_band_is_flagged_and_the_session_says_so(tmp_path, last):
    per = {0: (1.0, 0.005), 1: (0.2, 0.005)}
    per[1 if last else 0] = (0.2, 1.1)  # +550 %
    out, lines = _run(tmp_path, ModelListener(per))
    k = 1 if last else 0
    assert out.status == "completed_model_disagrees", out.reason
    assert f"step(s) {k + 1} outside the twin's band" in out.reason
    assert "OUTSIDE ±25 %" in lines[k] and "OUTSIDE" not in lines[1 - k]
    with S.open(out.path) as s:
        assert s.status == "completed_model_disagrees" and s.steps_done == 2
        summ = s.summary
        assert list(summ["model_outside"]) == [float(i == k) for i in range(2)]
        assert list(summ["model_band_pct"]) == [25.0, 25.0]
        assert list(summ["status"]) == ["completed", "completed"]  # the steps ran through
    assert _exit_code_of(out, debug=False) == EXIT_MODEL_DISAGREES == 5


def test_no_result_is_not_applicable_and_the_band_is_the_protocols(tmp_path):
    # step 1 without the twin's result, step 0 well inside: completed, exit 0
    out, lines = _run(tmp_path / "a", ModelListener({0: (1.0, 0.01)}))
    assert out.status == "completed", out.reason
    assert _exit_code_of(out, debug=False) == EXIT_OK
    with S.open(out.path) as s:
        assert s.summary["model_outside"].tolist()[0] == 0.0
        assert math.isnan(s.summary["model_outside"].tolist()[1])
    # the protocol sets the band: +550 % inside a band of 1000 %, and null counts nothing
    bad = {0: (0.2, 1.1), 1: (0.2, 1.1)}
    out, _ = _run(
        tmp_path / "b", ModelListener(bad), "residuals:\n  verdict: {flow_error_pct: 1000}\n"
    )
    assert out.status == "completed", out.reason
    out, _ = _run(
        tmp_path / "c", ModelListener(bad), "residuals:\n  verdict: {flow_error_pct: null}\n"
    )
    assert out.status == "completed", out.reason
    out, _ = _run(
        tmp_path / "d", ModelListener(bad), "residuals:\n  verdict: {flow_error_pct: 100}\n"
    )
    assert out.status == "completed_model_disagrees" and "±100 %" in out.reason


def test_the_band_in_force_protocol_then_rig_file_then_default(tmp_path):
    assert band_of(40.0, True, 60.0) == 40.0
    assert band_of(None, True, 60.0) is None  # the protocol's null: not counted
    assert band_of(25.0, False, 60.0) == 60.0  # the protocol gives none: the rig file's
    assert band_of(25.0, False, None) == DEFAULT_FLOW_BAND_PCT
    bad = {0: (0.2, 1.1), 1: (0.2, 1.1)}  # +550 %
    out, lines = _run(tmp_path / "a", ModelListener(bad), rig_band=1000.0)
    assert out.status == "completed", out.reason
    out, lines = _run(tmp_path / "b", ModelListener(bad), rig_band=100.0)
    assert out.status == "completed_model_disagrees" and "±100 %" in out.reason
    assert "OUTSIDE ±100 %" in lines[0]
    # the protocol's band wins over the rig file's
    proto = "residuals:\n  verdict: {flow_error_pct: 1000}\n"
    out, _ = _run(tmp_path / "c", ModelListener(bad), proto, rig_band=100.0)
    assert out.status == "completed", out.reason


# ------------------------------------------------------------------ E_n (issue 28)
def test_en_is_the_normalised_error_of_iso_13528():
    from rig.run.verdict import agreement, agreement_words

    r = {
        "flow_lpm": 0.500,
        "flow_lpm_U": 0.003,
        "flow_model_lpm": 0.504,
        "flow_model_lpm_U": 0.004,
        "model_complete": 1.0,
    }
    a = agreement(r)
    assert a["flow_En"] == pytest.approx(0.004 / 0.005)  # sqrt(3^2 + 4^2) = 5
    assert a["model_agrees"] == 1.0
    assert agreement_words({**r, **a}) == "E_n +0.80: agrees within uncertainty"
    far = agreement({**r, "flow_model_lpm": 0.490})
    assert far["flow_En"] == pytest.approx(-2.0) and far["model_agrees"] == 0.0
    assert "DISAGREES beyond uncertainty" in agreement_words({**r, **far})


def test_en_is_na_without_a_complete_model_or_an_uncertainty():
    from rig.run.verdict import agreement, agreement_words

    base = {"flow_lpm": 0.5, "flow_lpm_U": 0.003, "flow_model_lpm": 0.5, "flow_model_lpm_U": 0.0}
    assert math.isnan(agreement(base)["flow_En"])  # model_complete missing: the twin lagged
    done = {**base, "model_complete": 1.0}
    assert agreement(done)["flow_En"] == 0.0  # U_model 0 (no tolerances): U_meas alone
    assert math.isnan(agreement({**done, "flow_lpm_U": math.nan})["flow_En"])
    assert agreement_words({"flow_En": math.nan}) == ""


# ------------------------------------------- the criterion: band or E_n (issue 28's last item)
def test_criterion_en_judges_on_en_and_the_band_only_without_one():
    from rig.run.results import format_step_line
    from rig.run.steps import StepBook
    from rig.run.verdict import agreement, judged_on_en

    # -2 % off the model: inside the 25 % band, but E_n -3.2 (U 0.003 and 0.004 L/min)
    r = {
        "flow_lpm": 0.784,
        "flow_lpm_U": 0.003,
        "flow_model_lpm": 0.800,
        "flow_model_lpm_U": 0.004,
        "flow_error_lpm": -0.016,
        "flow_error_pct": -2.0,
        "model_complete": 1.0,
    }
    r.update(judge(r, DEFAULT_FLOW_BAND_PCT))
    assert verdict_word(r) == "ok" and r["model_judged_en"] == 0.0
    band = {**r, **agreement(r)}  # the default criterion: the band stands
    assert verdict_word(band) == "ok" and not judged_on_en(band)
    en = {**r, **agreement(r, "en")}
    assert en["flow_En"] == pytest.approx(0.016 / 0.005)
    assert verdict_word(en) == "outside" and judged_on_en(en)
    # and the other way: +550 % outside the band, E_n within (a U of 2 L/min: made up)
    wide = {**r, "flow_lpm": 1.1, "flow_model_lpm": 0.2, "flow_error_lpm": 0.9}
    wide.update(judge(wide, DEFAULT_FLOW_BAND_PCT))
    wide.update(flow_lpm_U=2.0, flow_model_lpm_U=0.5)
    assert verdict_word({**wide, **agreement(wide)}) == "outside"
    assert verdict_word({**wide, **agreement(wide, "en")}) == "ok"
    # no E_n (no U_meas: fewer than four cycles): the band's verdict, never passed unseen
    no_u = {**wide, "flow_lpm_U": math.nan}
    fb = {**no_u, **agreement(no_u, "en")}
    assert verdict_word(fb) == "outside" and fb["model_judged_en"] == 0.0
    # the step line says which judged
    plan = P.parse(text() + "residuals:\n  verdict: {criterion: en}\n", "p.yaml")
    step = plan.steps[0]
    line = format_step_line(step, 2, en, "", "en")
    assert "E_n +3.20: DISAGREES beyond uncertainty (the verdict, on E_n)" in line
    assert "OUTSIDE ±" not in line  # the band did not judge it
    assert "no E_n: outside on the band" in format_step_line(step, 2, fb, "", "en")
    assert "OUTSIDE ±25 %" in format_step_line(step, 2, fb, "", "en")
    # and the session's reason
    book = StepBook(plan, None, None, print, lambda: None, 0.01)  # type: ignore[arg-type]
    assert book.criterion == "en"
    book.judged(0, en)
    book.judged(1, fb)
    why = book.why_outside()
    assert "step(s) 1, 2 outside the twin's verdict" in why
    assert "1 beyond their uncertainty (|E_n| > 1)" in why and "1 without an E_n" in why


def test_the_criterion_is_validated_like_the_rest_of_the_protocol():
    from rig.protocol.schema import ProtocolError

    assert P.parse(text(), "p.yaml").protocol.residuals.verdict.criterion == "band"
    for bad, field in (
        ("  verdict: {criterion: En}\n", "residuals.verdict.criterion"),
        ("  warn: {en: 0}\n", "residuals.warn.en"),
        ("  abort: {en: 1000}\n", "residuals.abort.en"),
    ):
        with pytest.raises(ProtocolError) as e:
            P.parse(text() + "residuals:\n" + bad, "p.yaml")
        msg = str(e.value)
        assert msg.startswith("p.yaml:") and field in msg, msg
