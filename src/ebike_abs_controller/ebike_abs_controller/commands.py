"""Valve commands and controller phases, taken from the generated messages.

The numba cores compare plain integers; these names bind them to the constants of
``ebike_abs_msgs/ValveCommand`` and ``ebike_abs_msgs/AbsStatus``, so there is one definition of
each value: the ``.msg`` file. Importing the generated message classes needs no ``rclpy``.
"""

from ebike_abs_msgs.msg import AbsStatus, ValveCommand

COMMAND_APPLY = int(ValveCommand.APPLY)
COMMAND_HOLD = int(ValveCommand.HOLD)
COMMAND_RELEASE = int(ValveCommand.RELEASE)
COMMAND_NAMES = ('APPLY', 'HOLD', 'RELEASE')  # indexed by the command value

PHASE_PASSIVE = int(AbsStatus.PHASE_PASSIVE)
PHASE_APPLY = int(AbsStatus.PHASE_APPLY)
PHASE_RELEASE = int(AbsStatus.PHASE_RELEASE)
PHASE_HOLD = int(AbsStatus.PHASE_HOLD)
PHASE_FAULT = int(AbsStatus.PHASE_FAULT)
PHASE_NAMES = ('PASSIVE', 'APPLY', 'RELEASE', 'HOLD', 'FAULT')  # indexed by the phase value
