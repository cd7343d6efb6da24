"""ROS 2 node ``reference_controller``: bang-bang or peak-slip oracle ABS for reference runs.

Simulation only: it reads the plant's true slip, which no bike can measure. Same outputs,
fail-safe and lock-step behaviour as the ``cbm`` node (:mod:`ebike_abs_controller.cbm_node`):

* subscribes ``plant/state`` (ebike_abs_msgs/PlantState, sensor-data QoS);
* publishes ``abs/valve_command`` for every state (its header and ``step``), ``abs/status`` and
  ``/diagnostics``.

The controller (:mod:`ebike_abs_controller.baselines`) acts on the slip selected by
``slip_source``: ``relaxed`` (kappa, eq. 2.10, the slip the tyre force depends on; default) or
``kinematic`` (eq. 2.9). The wheel speed of the state feeds the acceleration estimate reported in
the status. Parameters: ``controller`` (``bangbang`` | ``oracle``), ``slip_source``, ``surface``
(the oracle's target is that surface's force peak, from ``config/tyres.yaml``),
``reference_slip``, ``oracle_band``, ``tyre_table_file``, ``wheel_radius_m``,
``estimator_window_samples``, ``sensor_timeout_s``, ``fault_recovery_samples``,
``status_rate_hz``; their defaults are the values of the installed ``config/cbm.params.yaml``,
as for the ``cbm`` node (``controller`` and ``slip_source`` default to ``bangbang`` and
``relaxed``).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import Any

from rclpy.qos import qos_profile_sensor_data

from ebike_abs_controller.cbm_node import AbsControllerNode
from ebike_abs_controller.node_params import ParameterSpec, run_node
from ebike_abs_controller.wheel_sample import wheel_sample
from ebike_abs_msgs.msg import PlantState

NODE_NAME = 'reference_controller'
CONTROLLERS = ('bangbang', 'oracle')
SLIP_SOURCES = ('relaxed', 'kinematic')
REFERENCE_SETTINGS = (
    'surface',
    'tyre_table_file',
    'reference_slip',
    'oracle_band',
    'wheel_radius_m',
    'estimator_window_samples',
)


class ReferenceControllerNode(AbsControllerNode):
    """The ``reference_controller`` node (see the module docstring).

    Parameters
    ----------
    **node_options
        Passed to :class:`rclpy.node.Node` (``context``, ``namespace``, ``parameter_overrides``...).

    Raises
    ------
    ConfigError
        A parameter or a config file is invalid (the message names the value).
    """

    def __init__(self, **node_options: Any) -> None:
        extra = [
            ParameterSpec(
                'controller',
                'bangbang',
                'reference controller: bang-bang slip control (eq. 2.17) or the peak-slip oracle',
                choices=CONTROLLERS,
            ),
            ParameterSpec(
                'slip_source', 'relaxed', 'plant slip the controller acts on', choices=SLIP_SOURCES
            ),
        ]
        super().__init__(NODE_NAME, REFERENCE_SETTINGS, extra, **node_options)
        self.create_subscription(
            PlantState, 'plant/state', self._on_plant_state, qos_profile_sensor_data
        )

    def _controller_kind(self, values: Mapping[str, Any]) -> str:
        return str(values['controller'])

    def _on_plant_state(self, state: PlantState) -> None:
        relaxed = self.get_parameter('slip_source').value == 'relaxed'
        slip = state.relaxed_slip if relaxed else state.kinematic_slip
        self._answer(state.header, state.step, wheel_sample(state.wheel_speed_radps), slip)


def main(args: list[str] | None = None) -> int:
    """Run the ``reference_controller`` node; returns its exit code (2 on bad parameters)."""
    return run_node(ReferenceControllerNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
