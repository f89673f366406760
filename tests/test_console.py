"""The console's short forms of the fit's long messages (calibrate.console): one short line per
iteration on the console, the full reason kept for the report."""

from calibrate.console import brief, event_lines, refusal_line, short_reason, trial_events

MONOTONE = ("the loading curve is not monotone: dp/drho < 0 on 1910–2132 kg/m^3 (Bézier "
            "junction between rho1 = 1860 and rho4 = 2150 kg/m^3): the power law (M = 2.1e+09 "
            "Pa, n = 0.54781) reaches p1 = 4.234e+08 Pa at rho1, too high for the Hugoniot; use "
            "M < 2.13951e+08 Pa")


def test_a_refusal_is_one_short_line():
    assert refusal_line(3, MONOTONE) == ("3 trial steps refused: the loading curve is not "
                                         "monotone; more damping")
    assert refusal_line(1, "n must be > 0 (got -1); the paper's sand has n = 1.8") == (
        "1 trial step refused: n must be > 0; more damping")
    assert len(short_reason("x" * 500)) == 60


def test_a_stop_message_keeps_its_reason_short():
    message = f"relative loss decrease below ftol, on the edge of the usable soils ({MONOTONE})"
    assert brief(message) == ("relative loss decrease below ftol, on the edge of the usable "
                              "soils (the loading curve is not monotone)")
    assert brief("stopped at max_iter = 5") == "stopped at max_iter = 5"


def test_the_report_keeps_the_full_reasons():
    history = [{"iteration": 1, "accepted": True},
               {"iteration": 2, "accepted": True, "refusals": 4, "refused_because": MONOTONE},
               {"iteration": 3, "accepted": False, "unstable": ["flat 400 m/s peak_force"]}]
    events = trial_events(history)
    assert [e["iteration"] for e in events] == [2, 3]
    lines = event_lines(events, "mpm4, ")
    assert lines[0].startswith("mpm4, iteration 2: 4 trial step(s) refused")
    assert MONOTONE in lines[0]
    assert "unstable run of flat 400 m/s peak_force" in lines[1]
