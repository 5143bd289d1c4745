"""
bag_player: replay a bag with its original timing, types and QoS, never driving by accident.

The recorded CDR bytes are published as they are (``Publisher.publish(bytes)``), each topic
with the type it was recorded with and the QoS its publishers offered. Timing comes from the
log times, scaled by ``rate`` and scheduled against the monotonic clock from one anchor, so
sleep errors never add up. Before the first message the player waits (at most
``wait_for_subscribers_timeout``) until every played topic has a matched subscriber.

A replay must not act on a running robot, and a lab looking at a bag wants it under its
recorded names (as ``ros2 bag play`` does: the Foxglove layout and RViz then show it). With
``prefix_topics`` ``acted_on`` (the default) the player watches the graph for
``discovery_time``, then publishes under ``topic_prefix`` (``/replay``) only the topics a live
node of ours that acts on them subscribes to (bridge, kinematics, gait, trial runner, bringup:
no live gait receives an old ``bridge_state``), and every other topic under its recorded name;
a topic so published that such a node subscribes to later is no longer played (said once).
With ``all`` every topic goes under the prefix. Topics that drive motors (``joint_targets``,
``motor_goals``) are refused while any acting node of ours is in the domain (with ``all``:
always), unless ``allow_motor_topics`` is true; then they are published under their recorded
names with ``header.stamp`` set to now, so the bridge takes them as fresh, through its goal
slew. The player says at start where each topic goes and why.

Exit status of the executable: 0 played to the end, 1 nothing to play or bad parameters
(a start_offset past the end), 2 the bag cannot be read (the log names file and byte offset)
or rcl refused the --ros-args, 3 playback failed (the log says why).
"""

import itertools
import threading
import time
from typing import Dict, List, Optional

from builtin_interfaces.msg import Time
from periwave_ros.core import recording as R
from periwave_ros.core.bag import BagError, BagFormatError, open_bag
from periwave_ros.core.params import ParamError
from periwave_ros.core.topic_selection import PREFIX_ALL
from periwave_ros.ros_graph import acting_nodes, acting_subscribers
from periwave_ros.ros_main import run_node
from periwave_ros.ros_params import NodeParameters
import rclpy
from rclpy.duration import Duration
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile
from rclpy.qos import ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

#: How often the playback thread looks for acting nodes subscribing to recorded names [s].
GRAPH_WATCH_PERIOD_S = 0.25

#: After every topic has matched, wait this long before the first message [s]: matching is
#: seen on the publisher's side first, and a best-effort subscriber may need a moment more.
MATCH_GRACE_S = 0.1

_RELIABILITY = {'reliable': ReliabilityPolicy.RELIABLE,
                'best_effort': ReliabilityPolicy.BEST_EFFORT,
                'system_default': ReliabilityPolicy.SYSTEM_DEFAULT}
_DURABILITY = {'transient_local': DurabilityPolicy.TRANSIENT_LOCAL,
               'volatile': DurabilityPolicy.VOLATILE,
               'system_default': DurabilityPolicy.SYSTEM_DEFAULT}
_LIVELINESS = {'automatic': LivelinessPolicy.AUTOMATIC,
               'manual_by_topic': LivelinessPolicy.MANUAL_BY_TOPIC,
               'system_default': LivelinessPolicy.SYSTEM_DEFAULT}


class PlayerError(RuntimeError):
    """The player cannot start: nothing to play, no bag given (the message says which)."""


#: Exit status of a playback thread that failed for a reason other than the bag's format.
EXIT_PLAYBACK_FAILED = 3


def profile_from_offer(offer: R.QosOffer) -> QoSProfile:
    """Build the rclpy QoSProfile the player offers from a plain offer."""
    def duration(ns: int) -> Duration:
        return Duration(nanoseconds=min(int(ns), R.DURATION_INFINITE_NS))

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=max(1, offer.depth),
        reliability=_RELIABILITY.get(offer.reliability, ReliabilityPolicy.RELIABLE),
        durability=_DURABILITY.get(offer.durability, DurabilityPolicy.VOLATILE),
        deadline=duration(offer.deadline_ns), lifespan=duration(offer.lifespan_ns),
        liveliness=_LIVELINESS.get(offer.liveliness, LivelinessPolicy.SYSTEM_DEFAULT),
        liveliness_lease_duration=duration(offer.liveliness_lease_duration_ns),
        avoid_ros_namespace_conventions=offer.avoid_ros_namespace_conventions)


def describe_format_error(error: BagFormatError) -> str:
    """Return the one-line error a user sees for an unreadable bag."""
    return f'cannot play {error.path}: unreadable at byte offset {error.offset}: {error.reason}'


class BagPlayer(Node):
    """Publishes a bag's messages with their recorded timing, types and QoS."""

    def __init__(self, node_name: str = 'bag_player', **kwargs):
        super().__init__(node_name, **kwargs)
        self._params = NodeParameters(self, R.PLAYER_TABLE)
        self._reader = None
        self._topic_publishers: Dict[str, object] = {}
        self._restamp: Dict[str, type] = {}  # motor topics: message type to re-stamp with
        self._names: Dict[str, str] = {}  # played topic -> the name it is published under
        self._watched: List[str] = []  # published under the recorded name, not re-stamped
        self._dropped: Dict[str, str] = {}  # topic -> the acting nodes that subscribed later
        self._next_watch = 0.0
        self._acted: Dict[str, str] = {}
        self._kinds: Dict[str, tuple] = {}  # topic -> (message type, QoS profile)
        self._clock_publisher = None
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._clock_lock = threading.Lock()
        self._playback_clock: Optional[R.PlaybackClock] = None
        self._paused = False
        self.published_count = 0
        self.exit_code: Optional[int] = None
        self.error: Optional[BaseException] = None
        #: Completed (with the exit code) when playback ends on its own or fails.
        self.done = Future()
        self._done_guard = self.create_guard_condition(self._on_done_guard)
        self.create_service(Trigger, '~/pause', self._on_pause)
        self.create_service(Trigger, '~/resume', self._on_resume)

    # -- public API --------------------------------------------------------------------
    def load(self) -> List[str]:
        """
        Open the bag, choose the topics and create their publishers; return the topics.

        Raises BagFormatError / BagError for an unreadable bag, PlayerError if nothing can
        be played.
        """
        p = self._params.values
        if not p.bag:
            raise PlayerError('parameter bag is empty: give a bag directory or an .mcap file')
        self._reader = open_bag(p.bag)
        if self._reader.empty:
            raise PlayerError(f'nothing to play: {p.bag} is empty ('
                              + ', '.join(f'{f.name} has 0 bytes' for f in self._reader.files)
                              + ': nothing was ever written)')
        cut = self._reader.truncations
        if cut:
            # The recorder was killed (or is still writing): refuse rather than replay part of
            # a trial without saying so.
            raise BagFormatError(
                cut[0].path, cut[0].offset,
                f'the file is truncated ({cut[0].reason}; the file has {cut[0].file_size} '
                'bytes): it is still being written, or its recorder was killed; complete it '
                f'with `bag_tool repair {cut[0].path.parent}`')
        self._check_metadata(p.bag)
        if not self._reader.message_count:
            raise PlayerError(f'nothing to play: {p.bag} holds no messages')
        duration_ns = self._reader.duration_ns
        if int(round(p.start_offset * 1e9)) > duration_ns:
            raise PlayerError(f'start_offset {p.start_offset:g} s is past the end of {p.bag}, '
                              f'which lasts {duration_ns / 1e9:.3f} s (from its first message '
                              'to its last): nothing would be played')
        infos = self._reader.topics()
        selected = self._select(infos, p)
        selected = self._choose_names(selected, p)
        for topic in selected:
            info = infos[topic]
            try:
                msg_type = R.import_message(info.type_name)
            except ImportError as error:
                self.get_logger().warning(f'not playing {topic}: {error}')
                continue
            motor = R.is_motor_topic(topic) and p.allow_motor_topics
            if motor:
                if not hasattr(msg_type(), 'header'):
                    self.get_logger().warning(
                        f'not playing {topic}: {info.type_name} has no header.stamp to '
                        're-stamp, and a stale stamp would be refused by the bridge')
                    continue
                self._restamp[topic] = msg_type
            try:
                offers = R.parse_offers(info.offered_qos_profiles)
            except ValueError as error:
                self.get_logger().warning(f'{topic}: recorded QoS unreadable ({error}); '
                                          'offering the default')
                offers = []
            offer, warning = R.adapt_offer_to_recorded_offers(offers)
            if warning:
                self.get_logger().warning(f'{topic}: {warning}')
            name = self._names[topic]
            self._kinds[topic] = (msg_type, profile_from_offer(offer))
            self._topic_publishers[topic] = self.create_publisher(
                msg_type, name, self._kinds[topic][1])
        if not self._topic_publishers:
            raise PlayerError(f'nothing to play from {p.bag}')
        self._announce(p)
        if p.publish_clock:
            self._clock_publisher = self.create_publisher(
                Clock, '/clock', QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        self.get_logger().info(f'playing {p.bag}: ' + ', '.join(sorted(self._topic_publishers)))
        return sorted(self._topic_publishers)

    def _check_metadata(self, bag: str) -> None:
        """Say where metadata.yaml disagrees with the files; refuse if a file is missing."""
        problems = self._reader.metadata_problems()
        if not problems:
            return
        missing = [text.replace('it lists', 'lists', 1) for text in problems
                   if 'does not exist' in text]
        if missing:
            raise BagError(f'{bag}: metadata.yaml ' + '; '.join(missing)
                           + ': part of the recording is missing (if it is gone for good, '
                           f'`bag_tool repair {bag}` rewrites metadata.yaml from the files)')
        self.get_logger().warning(
            f'{bag}: metadata.yaml disagrees with the files, which are played as they are: '
            + '; '.join(problems) + f' (`bag_tool repair {bag}` rewrites it)')

    def _choose_names(self, selected: List[str], p) -> List[str]:
        """
        Decide the name each topic is published under; return the topics still played.

        ``all``: every topic under the prefix, motor topics refused. ``acted_on``: after
        ``discovery_time`` of the graph, the topics an acting node subscribes to under the
        prefix, motor topics refused while any acting node is in the domain, the rest under
        their recorded names. Allowed motor topics: the recorded name, re-stamped.
        """
        everything = p.prefix_topics == PREFIX_ALL
        acted, live = {}, []
        if not everything:
            if p.discovery_time > 0:
                self._stop.wait(p.discovery_time)
            acted = acting_subscribers(self, selected)
            live = acting_nodes(self)
        played, refused = [], []
        for topic in selected:
            if R.is_motor_topic(topic):
                if p.allow_motor_topics:
                    self._names[topic] = topic
                elif everything or live:
                    refused.append(topic)
                    continue
                else:
                    self._names[topic] = topic
                    self._watched.append(topic)
            elif everything or topic in acted:
                self._names[topic] = R.replay_name(topic, p.topic_prefix)
                if not p.topic_prefix:
                    self._watched.append(topic)  # told: the warning below
            else:
                self._names[topic] = topic
                self._watched.append(topic)
            played.append(topic)
        self._acted = acted
        if refused:
            self._log_refused(refused, 'prefix_topics is all' if everything else
                              'live nodes of ours are in the domain: ' + ', '.join(live))
        if not p.topic_prefix:
            self._watched = [t for t in self._watched if t not in acted]
        return played

    def _log_refused(self, refused: List[str], why: str) -> None:
        self.get_logger().warning(
            'refusing to publish ' + ', '.join(refused) + f': these topics drive the motors '
            f'({why}); set allow_motor_topics:=true to replay them')

    def _log_prefixed(self, prefixed: List[str], p) -> None:
        why = ('prefix_topics is all' if p.prefix_topics == PREFIX_ALL else
               'live nodes of ours use them: ' + '; '.join(
                   f'{t} by {self._acted[t]}' for t in prefixed))
        self.get_logger().info(
            f'replaying under {p.topic_prefix} (topic_prefix), where no live node listens: '
            + ', '.join(self._names[t] for t in prefixed) + f' ({why})')

    def _reroute(self) -> None:
        """
        Before the first message: route again what live nodes found since load() use.

        Discovery on a loaded machine can take longer than ``discovery_time``; nothing has
        been published yet, so a topic planned under its recorded name that an acting node
        uses now goes under the prefix (a motor topic: refused) and is waited for again.
        """
        p = self._params.values
        if not self._watched:
            return
        acted = acting_subscribers(self, self._watched)
        live = acting_nodes(self)
        refused = [t for t in self._watched if R.is_motor_topic(t) and (live or t in acted)]
        moved = [t for t in acted if t not in refused]
        for topic in refused:
            self.destroy_publisher(self._topic_publishers.pop(topic))
            self._watched.remove(topic)
        if refused:
            self._log_refused(refused, 'live nodes of ours are in the domain: '
                              + ', '.join(live))
        for topic in moved:
            self._acted[topic] = acted[topic]
            self._watched.remove(topic)
            if not p.topic_prefix:
                continue
            self.destroy_publisher(self._topic_publishers[topic])
            self._names[topic] = R.replay_name(topic, p.topic_prefix)
            msg_type, profile = self._kinds[topic]
            self._topic_publishers[topic] = self.create_publisher(
                msg_type, self._names[topic], profile)
        if moved and p.topic_prefix:
            self._log_prefixed(moved, p)
            self._wait_for_subscribers(moved)
        elif moved:
            self.get_logger().warning(
                'topic_prefix is empty: replaying under the recorded names, where live nodes '
                'act on ' + '; '.join(f'{t} ({self._acted[t]})' for t in moved))

    def _announce(self, p) -> None:
        """Say at start where the replay goes, and why."""
        log = self.get_logger()
        plain = sorted(t for t in self._topic_publishers if t not in self._restamp)
        prefixed = [t for t in plain if self._names[t] != t]
        recorded = [t for t in plain if self._names[t] == t]
        if prefixed:
            self._log_prefixed(prefixed, p)
        if recorded and p.prefix_topics == PREFIX_ALL:  # and topic_prefix is empty
            acted_on = [t for t in recorded if R.acted_on_by_live_nodes(t)]
            if acted_on:
                log.warning('topic_prefix is empty: replaying under the recorded names, where '
                            'a running stack acts on ' + ', '.join(acted_on)
                            + ' (an old bridge_state pauses a live gait, old motor_states '
                            'feed the live kinematics)')
        elif recorded:
            acted_on = [t for t in recorded if t in self._acted]
            if acted_on:
                log.warning('topic_prefix is empty: replaying under the recorded names, where '
                            'live nodes act on ' + '; '.join(
                                f'{t} ({self._acted[t]})' for t in acted_on)
                            + ' (an old bridge_state pauses a live gait, old motor_states '
                            'feed the live kinematics)')
            others = [t for t in recorded if t not in self._acted]
            if others:
                log.info('replaying under the recorded names (no live node of ours uses '
                         'them; one that takes one up later stops it): '
                         + ', '.join(others))
        if self._restamp:
            log.warning('allow_motor_topics: PUBLISHING ' + ', '.join(sorted(self._restamp))
                        + ' to any running bridge, header.stamp re-stamped to now: the robot '
                        'will move (a goal far from the present position is caught up with '
                        "at the bridge's goal_catch_up_speed)")

    def start(self) -> None:
        """Start playback in its own thread (call :meth:`load` first)."""
        if not self._topic_publishers:
            raise PlayerError('load() the bag first')
        self._thread = threading.Thread(target=self._run, name='bag_player', daemon=True)
        self._thread.start()

    def pause(self) -> bool:
        """Hold playback; return False if it was paused already."""
        with self._clock_lock:
            if self._paused:
                return False
            self._paused = True
            if self._playback_clock is not None:
                self._playback_clock.pause(time.monotonic_ns())
        self._wake.set()
        return True

    def resume(self) -> bool:
        """Continue playback where it was held; return False if it was not paused."""
        with self._clock_lock:
            if not self._paused:
                return False
            self._paused = False
            if self._playback_clock is not None:
                self._playback_clock.resume(time.monotonic_ns())
        self._wake.set()
        return True

    def close(self) -> None:
        """Stop playback and wait for the playback thread."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._reader is not None and hasattr(self._reader, 'close'):
            self._reader.close()

    # -- selection -----------------------------------------------------------------------
    def _select(self, infos, p) -> List[str]:
        if p.topics:
            wanted = [t if t.startswith('/') else '/' + t for t in p.topics]
            missing = [t for t in wanted if t not in infos]
            if missing:
                self.get_logger().warning('not in the bag: ' + ', '.join(missing))
            selected = [t for t in wanted if t in infos]
        else:
            selected = sorted(infos)
        return selected

    # -- playback thread -----------------------------------------------------------------
    def _run(self) -> None:
        code = 0
        try:
            self._wait_for_subscribers()
            self._reroute()
            loop = self._params.values.loop
            if not self._topic_publishers:
                code = 1
                self.get_logger().error('nothing left to play: every topic was refused')
            while code == 0 and not self._stop.is_set():
                self._play_once()
                if not loop:
                    break
        except BagFormatError as error:
            self.error, code = error, 2
            self.get_logger().error(describe_format_error(error))
        except BagError as error:
            self.error, code = error, 2
            self.get_logger().error(f'cannot play {self._params.values.bag}: {error}')
        except Exception as error:  # noqa: B902 - any failure must end the player, said once
            self.error, code = error, EXIT_PLAYBACK_FAILED
            self.get_logger().error(
                f'playback of {self._params.values.bag} failed after {self.published_count} '
                f'messages: {type(error).__name__}: {error}')
        self.exit_code = code
        if code == 0 and not self._stop.is_set():
            self.get_logger().info(f'playback finished ({self.published_count} messages)')
        self._done_guard.trigger()

    def _on_done_guard(self) -> None:
        if not self.done.done():
            self.done.set_result(self.exit_code)

    def _wait_for_subscribers(self, topics: Optional[List[str]] = None) -> None:
        timeout = self._params.values.wait_for_subscribers_timeout
        if timeout <= 0:
            return
        deadline = time.monotonic() + timeout
        topics = list(self._topic_publishers) if topics is None else topics
        missing = list(topics)
        while not self._stop.is_set():
            missing = [t for t in topics
                       if self._topic_publishers[t].get_subscription_count() == 0]
            if not missing or time.monotonic() >= deadline:
                break
            self._stop.wait(0.02)
        if missing:
            self.get_logger().warning(
                f'starting after {timeout:g} s without a subscriber on: ' + ', '.join(missing))
        else:
            self._stop.wait(MATCH_GRACE_S)

    def _play_once(self) -> None:
        p = self._params.values
        start_ns = self._reader.start_time_ns + int(round(p.start_offset * 1e9))
        publishers = self._topic_publishers
        messages = self._reader.messages(topics=list(publishers), start_time_ns=start_ns)
        first = next(messages, None)  # read before the clock starts: opening costs ms
        if first is None:
            return
        with self._clock_lock:
            now = time.monotonic_ns()
            self._playback_clock = R.PlaybackClock(start_ns, now, p.rate)
            if self._paused:
                self._playback_clock.pause(now)
        for message in itertools.chain((first,), messages):
            if not self._sleep_until(message.log_time_ns):
                return
            self._watch_graph()
            if message.topic in self._dropped:
                continue
            if self._clock_publisher is not None:
                sec, nanosec = divmod(message.log_time_ns, 1_000_000_000)
                self._clock_publisher.publish(Clock(clock=Time(sec=sec, nanosec=nanosec)))
            data = message.data
            msg_type = self._restamp.get(message.topic)
            if msg_type is not None:
                msg = deserialize_message(data, msg_type)
                msg.header.stamp = self.get_clock().now().to_msg()
                data = serialize_message(msg)
            publishers[message.topic].publish(data)
            self.published_count += 1

    def _watch_graph(self) -> None:
        """Stop a topic under its recorded name that an acting node subscribes to now."""
        if not self._watched or time.monotonic() < self._next_watch:
            return
        self._next_watch = time.monotonic() + GRAPH_WATCH_PERIOD_S
        for topic, nodes in acting_subscribers(self, self._watched).items():
            self._dropped[topic] = nodes
            self._watched.remove(topic)
            # gone from the graph, and with it a latched message kept for late joiners
            self.destroy_publisher(self._topic_publishers[topic])
            self.get_logger().error(
                f'no longer replaying {topic}: a live node of ours uses it now ({nodes}) and '
                'would act on the replay or see it mixed with live data (restart the player to '
                'replay it under topic_prefix)')

    def _sleep_until(self, log_ns: int) -> bool:
        """Wait until the message logged at ``log_ns`` is due; False if stopped meanwhile."""
        while not self._stop.is_set():
            with self._clock_lock:
                paused = self._playback_clock.paused
                remaining_ns = self._playback_clock.deadline_ns(log_ns) - time.monotonic_ns()
            if not paused and remaining_ns <= 0:
                return True
            self._wake.clear()
            self._wake.wait(0.1 if paused else min(remaining_ns * 1e-9, 0.1))
        return False

    # -- services ------------------------------------------------------------------------
    def _on_pause(self, request, response):
        response.success = self.pause()
        response.message = 'paused' if response.success else 'already paused'
        return response

    def _on_resume(self, request, response):
        response.success = self.resume()
        response.message = 'resumed' if response.success else 'not paused'
        return response


def _play(node: 'BagPlayer') -> int:
    node.load()
    node.start()
    rclpy.spin_until_future_complete(node, node.done)
    return node.exit_code or 0


def main(args=None) -> int:
    """Play the bag once (or forever with loop) and exit with 0, 1 or 2 (see module doc)."""
    return run_node(BagPlayer, args, name='bag_player', run=_play, errors=[
        ((BagFormatError,), 2, describe_format_error),
        ((BagError, OSError), 2, lambda e: f'cannot play: {e}'),
        ((PlayerError, ParamError, InvalidParameterValueException), 1, str),
    ])


if __name__ == '__main__':
    raise SystemExit(main())
