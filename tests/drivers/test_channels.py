"""The one channel table (drivers/channels.py) against the model's own signal table."""

from drivers.channels import CHANNELS, MODEL_SIGNAL, RELATIVE
from model import SIGNAL_UNITS
from model.units import M3S_TO_LPM, lpm_to_m3s, m3s_to_lpm


def test_every_model_signal_exists_in_the_model_with_the_channel_s_units():
    for name, sig in MODEL_SIGNAL.items():
        assert sig in SIGNAL_UNITS, (name, sig)
        assert SIGNAL_UNITS[sig] == CHANNELS[name].units, (name, sig, SIGNAL_UNITS[sig])


def test_relative_channels_are_positions():
    assert RELATIVE == {"x_L"} and CHANNELS["x_L"].units == "m"


def test_flow_conversion_closed_form():
    # 1 L/min = 1e-3 m^3 / 60 s
    assert M3S_TO_LPM == 60_000.0
    assert abs(lpm_to_m3s(1.0) - 1e-3 / 60.0) < 1e-18
    assert abs(m3s_to_lpm(lpm_to_m3s(0.49)) - 0.49) < 1e-15  # one rounding each way
