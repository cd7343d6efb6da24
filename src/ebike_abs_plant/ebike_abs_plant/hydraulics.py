"""Caliper pressure from the modulator's valve states (thesis section 2.5).

The pressure moves at a limited rate ``r`` (110 bar/s, table 2.3):

* hold valve open, release valve closed: rises toward the lever pressure, ``dP/dt = +r``;
* release valve open (whatever the hold valve): falls toward 0, ``dP/dt = -r``;
* both closed: held, ``dP/dt = 0``.

The caliper is never above the lever (master) pressure: a rider who eases the lever lowers the
caliper pressure with it through the open hold valve, and the non-return path of the modulator
does the same when the hold valve is closed. It is never below 0.
"""

from ebike_abs_controller.jit import njit


@njit
def caliper_pressure_step(
    pressure_bar: float,
    lever_pressure_bar: float,
    hold_valve_open: bool,
    release_valve_open: bool,
    rate_barps: float,
    step_s: float,
) -> float:
    """Caliper pressure after ``step_s`` seconds of the valve states given."""
    if release_valve_open:
        pressure_bar -= rate_barps * step_s
    elif hold_valve_open:
        pressure_bar = min(pressure_bar + rate_barps * step_s, lever_pressure_bar)
    pressure_bar = min(pressure_bar, lever_pressure_bar)
    return max(pressure_bar, 0.0)
