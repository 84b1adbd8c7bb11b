"""The robust law's campaign flights (tests/test_robust_law.py) again, as users fly: real time, through
``fly → companion → plant`` as three processes over loopback UDP, judged on the plant's truth."""
import pytest

from companion.tools import demo, report
from mavlink_msgs.scenario import scenario_to_toml

from test_robust_law import DIVE, DOWNDRAFT, GUSTY


# The downdraft in the default run; the dive and the gusts in the slow forms (8 s each of real time).
@pytest.mark.parametrize("scn", [pytest.param(DIVE, marks=pytest.mark.slow), pytest.param(GUSTY, marks=pytest.mark.slow),
                                 DOWNDRAFT], ids=lambda s: s.name)
def test_robust_law_flights_hold_in_real_time(tmp_path, scn):
    path = tmp_path / f"{scn.name}.toml"
    path.write_text(scenario_to_toml(scn))
    s = report.summarize_run(demo.fly_experiment(str(path), tmp_path / "run", noise=True, realtime=True))
    assert s["source"] == "truth"
    (b,) = s["barriers"]
    assert b["rows_after_entry"] > 1000
    # measured: dive −290 mm, gusty +2.5 mm, downdraft −3.9 mm (lockstep −291, +1.3, −3.9)
    assert b["excess"] <= 0.005, f"{scn.name}: {b['excess'] * 1000:.1f} mm outside in real time"
