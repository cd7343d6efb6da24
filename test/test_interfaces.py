"""The generated ebike_abs_msgs interfaces: import, CDR round trip, DDS transport, the action.

All with the real rclpy and the real generated type support, in one process, on a private context.
"""

import importlib

import pytest
from action_msgs.msg import GoalStatus
from rclpy.action import ActionClient, ActionServer
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

from ebike_abs_msgs.action import RunEpisode
from ros_helpers import (
    MATCH_TIMEOUT_S,
    assert_messages_equal,
    fields_differing_from_default,
    filled_message,
    private_context,
    spin_until,
    wait_for_match,
)

MESSAGE_NAMES = [
    'PlantState',
    'WheelSpeed',
    'ValveCommand',
    'ValveState',
    'AbsStatus',
    'GenerationReport',
]
ACTION_PARTS = ['Goal', 'Result', 'Feedback']
TYPE_IDS = [f'msg/{name}' for name in MESSAGE_NAMES] + [
    f'action/RunEpisode.{part}' for part in ACTION_PARTS
]
RELIABLE = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE
)


def load_type(type_id: str) -> type:
    """Return the generated class of 'msg/Name' or 'action/Name.Part'."""
    kind, name = type_id.split('/')
    module = importlib.import_module(f'ebike_abs_msgs.{kind}')
    obj = module
    for part in name.split('.'):
        obj = getattr(obj, part)
    return obj


@pytest.mark.parametrize('type_id', TYPE_IDS)
def test_type_imports_with_type_support(type_id):
    msg_type = load_type(type_id)
    assert msg_type.get_fields_and_field_types(), f'{type_id} has no fields'
    # the C type support is loaded on first use; serialising exercises it
    assert isinstance(serialize_message(msg_type()), bytes)


def test_message_constants():
    from ebike_abs_msgs.msg import AbsStatus, ValveCommand

    assert (ValveCommand.APPLY, ValveCommand.HOLD, ValveCommand.RELEASE) == (0, 1, 2)
    assert AbsStatus.PHASE_FAULT == 4
    assert AbsStatus.FAULT_OUT_OF_ORDER == 3


@pytest.mark.parametrize('type_id', TYPE_IDS)
def test_serialization_round_trip(type_id):
    msg_type = load_type(type_id)
    message = filled_message(msg_type, seed=7)
    assert fields_differing_from_default(message) == set(msg_type.get_fields_and_field_types()), (
        'the test message must not leave any field at its default'
    )
    data = serialize_message(message)
    assert data != serialize_message(msg_type())
    decoded = deserialize_message(data, msg_type)
    assert_messages_equal(message, decoded)


@pytest.fixture(scope='module')
def talker_listener():
    """Two nodes of one private context spun by one executor, shared by the transport tests."""
    with private_context() as context:
        executor = SingleThreadedExecutor(context=context)
        talker = Node('interfaces_talker', context=context)
        listener = Node('interfaces_listener', context=context)
        executor.add_node(talker)
        executor.add_node(listener)
        try:
            yield executor, talker, listener
        finally:
            executor.shutdown(timeout_sec=1.0)
            talker.destroy_node()
            listener.destroy_node()


@pytest.mark.parametrize('type_id', TYPE_IDS)
def test_publish_and_receive_between_two_nodes(talker_listener, type_id):
    executor, talker, listener = talker_listener
    msg_type = load_type(type_id)
    topic = '/test_interfaces/' + type_id.replace('/', '_').replace('.', '_').lower()
    received = []
    publisher = talker.create_publisher(msg_type, topic, RELIABLE)
    subscription = listener.create_subscription(msg_type, topic, received.append, RELIABLE)
    try:
        assert wait_for_match(executor, publisher, subscription), f'{topic} did not match'
        message = filled_message(msg_type, seed=3)
        publisher.publish(message)
        assert spin_until(executor, lambda: received, MATCH_TIMEOUT_S), f'nothing on {topic}'
        assert len(received) == 1
        assert_messages_equal(message, received[0])
    finally:
        talker.destroy_publisher(publisher)
        listener.destroy_subscription(subscription)


def test_publish_between_two_contexts():
    """Two private contexts are two DDS participants: real discovery over loopback."""
    from ebike_abs_msgs.msg import WheelSpeed

    topic = '/test_interfaces/two_participants'
    received = []
    with private_context() as context_a, private_context() as context_b:
        executor = SingleThreadedExecutor(context=context_a)
        executor_b = SingleThreadedExecutor(context=context_b)
        talker = Node('participant_a', context=context_a)
        listener = Node('participant_b', context=context_b)
        executor.add_node(talker)
        executor_b.add_node(listener)
        try:
            publisher = talker.create_publisher(WheelSpeed, topic, RELIABLE)
            listener.create_subscription(WheelSpeed, topic, received.append, RELIABLE)
            assert wait_for_match(executor, publisher), 'participants did not discover each other'
            message = filled_message(WheelSpeed, seed=9)
            publisher.publish(message)
            assert spin_until(executor_b, lambda: received, MATCH_TIMEOUT_S), 'nothing received'
            assert_messages_equal(message, received[0])
        finally:
            executor.shutdown(timeout_sec=1.0)
            executor_b.shutdown(timeout_sec=1.0)
            talker.destroy_node()
            listener.destroy_node()


def test_run_episode_action_round_trip(make_node, ros_executor):
    server_node = make_node('run_episode_test_server')
    client_node = make_node('run_episode_test_client')
    goal = filled_message(RunEpisode.Goal, seed=11)
    result = filled_message(RunEpisode.Result, seed=5)
    feedback_sent = [filled_message(RunEpisode.Feedback, seed=k) for k in (1, 2, 3)]
    goals_served = []

    def execute(goal_handle):
        goals_served.append(goal_handle.request)
        for feedback in feedback_sent:
            goal_handle.publish_feedback(feedback)
        goal_handle.succeed()
        return result

    server = ActionServer(server_node, RunEpisode, '/test_interfaces/run_episode', execute)
    client = ActionClient(client_node, RunEpisode, '/test_interfaces/run_episode')
    feedback_received = []
    try:
        assert spin_until(ros_executor, client.server_is_ready, MATCH_TIMEOUT_S), 'no server'
        send = client.send_goal_async(
            goal, feedback_callback=lambda msg: feedback_received.append(msg.feedback)
        )
        assert spin_until(ros_executor, send.done, MATCH_TIMEOUT_S), 'goal not answered'
        goal_handle = send.result()
        assert goal_handle.accepted
        get_result = goal_handle.get_result_async()
        assert spin_until(ros_executor, get_result.done, MATCH_TIMEOUT_S), 'no result'
        # feedback is a topic: let it arrive if it lags behind the result service
        spin_until(ros_executor, lambda: len(feedback_received) == len(feedback_sent), 2.0)

        assert len(goals_served) == 1
        assert_messages_equal(goal, goals_served[0])
        answer = get_result.result()
        assert answer.status == GoalStatus.STATUS_SUCCEEDED
        assert_messages_equal(result, answer.result)
        assert len(feedback_received) == len(feedback_sent)
        for sent, got in zip(feedback_sent, feedback_received, strict=True):
            assert_messages_equal(sent, got)
    finally:
        client.destroy()
        server.destroy()
