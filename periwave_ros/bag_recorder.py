"""
bag_recorder: record the robot's topics and parameters into an MCAP bag (rosbag2 layout).

Raw subscriptions hand the serialized CDR bytes straight to :class:`BagWriter`; nothing is
deserialized on the hot path. They belong to a second node, ``<name>_intake``, that no
executor spins: a timer takes every waiting message every 5 ms, so the executor wakes 200
times a second, not once per message (that take is not public rclpy: :mod:`rclpy_take`;
without it, ``public=True``, an executor of its own spins the intake node in a thread and
the subscriptions' callbacks queue for the timer). A graph poll picks up topics and nodes
that appear later, a flush timer keeps what is on disk at most ``flush_period`` old, and each
node's parameters are snapshotted through its own parameter services without ever blocking
the executor.

In-process use (e.g. from ``bringup``)::

    recorder = BagRecorder(parameter_overrides=[Parameter('output_dir', value='/tmp/bags')])
    executor.add_node(recorder)
    path = recorder.start_recording()     # bag directory, also logged
    ...
    path = recorder.stop_recording()      # writes summary and metadata.yaml
    recorder.destroy_node()
"""

import collections
import os
from pathlib import Path
import threading
import time
from typing import Callable, Dict, List, Optional, Tuple

from periwave_ros import rclpy_take
from periwave_ros.core import recording as R
from periwave_ros.core.bag import BagError, BagWriteError, BagWriter, new_bag_dir
from periwave_ros.core.bag import parameter_snapshot
from periwave_ros.core.bag import TRIAL_METADATA_NAME
from periwave_ros.ros_graph import INTAKE_SUFFIX
from periwave_ros.ros_main import run_node, ServiceCalls
from periwave_ros.ros_params import NodeParameters
from rcl_interfaces.srv import GetParameters, ListParameters
import rclpy
from rclpy.exceptions import InvalidHandle
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import parameter_value_to_python
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger

_RELIABILITY = {'reliable': ReliabilityPolicy.RELIABLE,
                'best_effort': ReliabilityPolicy.BEST_EFFORT}
_DURABILITY = {'transient_local': DurabilityPolicy.TRANSIENT_LOCAL,
               'volatile': DurabilityPolicy.VOLATILE}


#: Period of the timer that takes the waiting messages of every recording subscription [s].
TAKE_PERIOD_S = 0.005
#: Most messages taken from one subscription per period (15 000 msg/s are 75 a period).
MAX_TAKE = 5000


def _never_called(data, info) -> None:
    """Stand in for the callback of a recording subscription: it is taken from, not spun."""


def _queue_into(pending: collections.deque):
    """Return the callback of a recording subscription on public rclpy: it queues (data, info)."""
    def queue(data, info) -> None:
        pending.append((data, info))
    return queue


class RecorderError(RuntimeError):
    """A start, stop or split that cannot be done now (the message says why)."""


def offer_from_profile(profile) -> R.QosOffer:
    """Convert an rclpy QoSProfile (from TopicEndpointInfo) to a plain offer."""
    return R.QosOffer(
        history=profile.history.name.lower(),
        depth=int(profile.depth),
        reliability=profile.reliability.name.lower(),
        durability=profile.durability.name.lower(),
        deadline_ns=int(profile.deadline.nanoseconds),
        lifespan_ns=int(profile.lifespan.nanoseconds),
        liveliness=profile.liveliness.name.lower(),
        liveliness_lease_duration_ns=int(profile.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


class _Recorded:
    """One recorded topic: its subscription, type and what its publishers offered."""

    __slots__ = ('subscription', 'type_name', 'offers', 'request', 'type_hash', 'msg_type',
                 'last_log_ns', 'pending')

    def __init__(self, subscription, type_name: str, offers: List[R.QosOffer],
                 request: R.RequestedQos, type_hash: str = '', msg_type=None):
        self.subscription = subscription
        self.msg_type = msg_type
        self.last_log_ns = 0  # log times of a topic never go back
        self.type_name = type_name
        self.offers = offers
        self.request = request
        self.type_hash = type_hash
        self.pending = collections.deque()  # public rclpy: what the callback got since a take


# a snapshot request unanswered this long is sent again (then twice as long, as ServiceCalls)
RESEND_FIRST_NS = int(ServiceCalls.RESEND_FIRST_S * 1e9)


class _Snapshot:
    """A pending parameter snapshot of one node: list_parameters, then get_parameters."""

    def __init__(self, node_name: str, generation: int, started_ns: int):
        self.node_name = node_name
        self.generation = generation
        self.started_ns = started_ns
        self.list_client = None
        self.get_client = None
        self.names: List[str] = []
        self.requested = False
        # the request in flight, sent again while its answer is missing: Fast DDS drops the
        # answer of a client it has not matched yet (see ros_main.ServiceCalls); both are
        # idempotent, and the first answer wins
        self.resend: Optional[Callable[[], None]] = None
        self.resend_at_ns = 0
        self.resend_gap_ns = RESEND_FIRST_NS


class BagRecorder(Node):
    """Records the selected topics, parameter snapshots and trial metadata into MCAP bags."""

    def __init__(self, node_name: str = 'bag_recorder', *, writer_factory=BagWriter,
                 public=None, **kwargs):
        super().__init__(node_name, **kwargs)
        self.public = (not rclpy_take.AVAILABLE) if public is None else public
        self._params = NodeParameters(self, R.RECORDER_TABLE, on_applied=self._on_params)
        self._writer_factory = writer_factory
        self._lock = threading.RLock()  # writer swaps vs. the hot path, if run multi-threaded
        self._writer = None
        self._bag_path: Optional[Path] = None
        self._generation = 0
        self._receive_clock: Optional[R.ReceiveClock] = None
        self._recorded: Dict[str, _Recorded] = {}
        self._warned: set = set()
        self._snapshots: Dict[str, _Snapshot] = {}
        self._snapshotted: set = set()
        self.last_error: Optional[str] = None
        p = self._params.values
        self.create_service(Trigger, '~/start', self._on_start)
        self.create_service(Trigger, '~/stop', self._on_stop)
        self.create_service(Trigger, '~/split', self._on_split)
        # The recording subscriptions live on a node no executor spins (see _on_take_timer).
        self._intake = rclpy.create_node(
            self.get_name() + INTAKE_SUFFIX, namespace=self.get_namespace(), context=self.context,
            use_global_arguments=False, start_parameter_services=False, enable_rosout=False)
        self._intake_executor = None
        if self.public:  # public rclpy: the callbacks queue, on a thread of their own
            self._intake_executor = SingleThreadedExecutor(context=self.context)
            self._intake_executor.add_node(self._intake)
            threading.Thread(target=self._intake_executor.spin, name='bag_intake',
                             daemon=True).start()
        self._take_timer = self.create_timer(TAKE_PERIOD_S, self._on_take_timer)
        self._flush_timer = self.create_timer(p.flush_period, self._on_flush_timer)
        self._discovery_timer = self.create_timer(p.discovery_period, self._on_discovery_timer)

    # -- public API --------------------------------------------------------------------
    @property
    def autostart(self) -> bool:
        """Return the ``autostart`` parameter: whether ``main()`` starts at once."""
        return self._params.values.autostart

    @property
    def recording(self) -> bool:
        """Return True while a bag is open."""
        return self._writer is not None

    @property
    def bag_path(self) -> Optional[Path]:
        """Return the directory of the current (or last) bag."""
        return self._bag_path

    def start_recording(self) -> Path:
        """
        Open a new bag and start recording; return its directory.

        Raises RecorderError if already recording, BagWriteError if the bag cannot be created.
        """
        with self._lock:
            if self._writer is not None:
                raise RecorderError(f'already recording to {self._bag_path}')
            self._open_bag()
            self._update_subscriptions()
            self._update_snapshots()
        self.get_logger().info(f'recording to {self._bag_path}')
        return self._bag_path

    def stop_recording(self) -> Path:
        """
        Close the bag (summary and metadata.yaml written) and stop; return its directory.

        Raises RecorderError if not recording.
        """
        with self._lock:
            if self._writer is None:
                raise RecorderError('not recording')
            self._on_take_timer()   # what arrived since the last take belongs to this bag
            writer, self._writer = self._writer, None
            self._drop_subscriptions()
            self._cancel_snapshots()
            self._close(writer)
        return self._bag_path

    def split(self) -> Tuple[Path, Path]:
        """
        Close the current bag and continue into a new one without a gap; return both paths.

        Subscriptions stay; the new bag gets the same channels, fresh parameter snapshots and
        the trial metadata as it is now.
        """
        with self._lock:
            if self._writer is None:
                raise RecorderError('not recording')
            self._on_take_timer()   # what arrived before the split belongs to the old bag
            old_writer, old_path = self._writer, self._bag_path
            self._cancel_snapshots()
            self._open_bag()
            for topic, rec in self._recorded.items():
                self._add_channel(topic, rec)
            self._close(old_writer, path=old_path)
            self._update_snapshots()
        self.get_logger().info(f'split: {old_path} closed, recording to {self._bag_path}')
        return old_path, self._bag_path

    def destroy_node(self) -> None:
        """Destroy the node and its intake node (which holds the recording subscriptions)."""
        super().destroy_node()
        if self._intake_executor is not None:
            self._intake_executor.shutdown(timeout_sec=1.0)
        self._intake.destroy_node()

    def close(self) -> None:
        """Stop recording if a bag is open (safe to call at any time, e.g. in ``finally``)."""
        if self._writer is not None:
            try:
                self.stop_recording()
            except RecorderError:
                pass

    # -- bag handling (callers hold the lock) -------------------------------------------
    def _open_bag(self) -> None:
        p = self._params.values
        start_ns = time.time_ns()
        parent = Path(os.path.expanduser(p.output_dir)).resolve()
        path = new_bag_dir(parent, trial_id=p.trial_id, time_ns=start_ns)
        parent.mkdir(parents=True, exist_ok=True)
        writer = self._writer_factory(path, flush_period_s=p.flush_period)
        receive_clock = R.ReceiveClock(time.time_ns(), time.monotonic_ns())
        try:
            writer.write_metadata('recording', {
                'recorder': self.get_fully_qualified_name(),
                'start_time_ns': str(start_ns),
            })
            self._write_trial(writer, p)
            params = self.get_parameters_by_prefix('')
            writer.write_metadata(*parameter_snapshot(
                self.get_fully_qualified_name(), {n: params[n].value for n in sorted(params)},
                time_ns=start_ns))
        except BaseException:
            # Do not leak a bag that never started: it holds no message yet, so remove it.
            try:
                writer.discard()
            except Exception as close_error:  # the original error is the one to report
                self.get_logger().error(f'could not remove {path}: {close_error}')
            raise
        self._receive_clock = receive_clock
        self._generation += 1
        self._snapshotted = set()
        self._writer, self._bag_path = writer, path

    def _write_trial(self, writer, p) -> None:
        trial = {'trial_id': p.trial_id}
        trial.update(R.parse_trial_metadata(p.trial_metadata))
        writer.write_metadata(TRIAL_METADATA_NAME, trial)

    def _close(self, writer, *, path: Optional[Path] = None) -> None:
        path = path or self._bag_path
        count = getattr(writer, 'message_count', '?')
        try:
            writer.close()
        except BagError as error:
            self.get_logger().error(
                f'closing {path} failed: {error}; the messages flushed before stay readable '
                f'(complete it with: bag_tool repair {path})')
            return
        self.get_logger().info(f'bag written: {path} ({count} messages)')

    def _fail(self, error: BagError) -> None:
        """Stop recording after a write error (disk full): log it clearly, keep what is there."""
        with self._lock:
            writer, self._writer = self._writer, None
            if writer is None:
                return
            self.last_error = str(error)
            self.get_logger().error(
                f'recording STOPPED: writing {self._bag_path} failed: {error}. Messages flushed '
                'before the failure stay readable; free space and call ~/start for a new bag.')
            self._drop_subscriptions()
            self._cancel_snapshots()
            try:
                writer.close()
            except BagError as close_error:
                self.get_logger().error(f'could not finish {self._bag_path}: {close_error}')
                return
            problem = getattr(writer, 'close_problem', None)
            if problem is not None:
                self.get_logger().error(f'{self._bag_path} is not complete: {problem}')
            else:
                self.get_logger().info(f'{self._bag_path} closed: summary and metadata.yaml '
                                       'written, readable as it is')

    def _add_channel(self, topic: str, rec: _Recorded) -> None:
        self._writer.add_topic(topic, rec.type_name,
                               offered_qos_profiles=R.serialize_offers(rec.offers),
                               type_description_hash=rec.type_hash)

    # -- the hot path ------------------------------------------------------------------
    def _on_take_timer(self) -> None:
        """
        Take every message waiting on the recording subscriptions and queue it in the bag.

        The subscriptions belong to the intake node, which no executor spins: a message
        does not wake the executor (each wake-up rebuilds its wait set, 0.1-0.3 ms, which at
        one wake-up per message cost three times rosbag2's CPU). This timer takes them in
        bursts instead, every TAKE_PERIOD_S, up to MAX_TAKE per topic. Log times come from
        the middleware's receive time, so taking later does not change them.
        """
        with self._lock:
            writer = self._writer
            if writer is None:
                return
            for topic, rec in self._recorded.items():
                if self.public:
                    pending = rec.pending
                    batch = [pending.popleft() for _ in range(min(len(pending), MAX_TAKE))]
                else:
                    try:
                        batch = rclpy_take.take(rec.subscription, MAX_TAKE)
                    except InvalidHandle:
                        continue  # destroyed meanwhile (stop, split, re-subscribe)
                if not batch:
                    continue
                stamps = self._receive_clock.stamp_many(
                    time.monotonic_ns(), time.time_ns(),
                    [info.get('received_timestamp') for _, info in batch])
                floor = rec.last_log_ns
                messages = []
                for (raw, info), log_ns in zip(batch, stamps):
                    if log_ns < floor:
                        log_ns = floor
                    floor = log_ns
                    messages.append((raw, log_ns, info.get('source_timestamp') or log_ns))
                rec.last_log_ns = floor
                try:
                    writer.write_many(topic, messages)
                except BagWriteError as error:
                    self._fail(error)
                    return

    def _on_flush_timer(self) -> None:
        with self._lock:
            if self._writer is None:
                return
            try:
                self._writer.flush()
            except BagWriteError as error:
                self._fail(error)

    # -- topics --------------------------------------------------------------------------
    def _explicit_topics(self) -> Optional[set]:
        """Return the resolved names of the ``topics`` parameter, or None for the defaults."""
        topics = self._params.values.topics
        if not topics:
            return None
        names = set()
        for topic in topics:
            try:
                names.add(self.resolve_topic_name(topic))
            except Exception as error:  # rclpy raises several types for a bad name
                self._warn_once(f'bad:{topic}', f'topics: cannot use {topic!r}: {error}')
        return names

    def _is_selected(self, topic: str, infos, explicit: Optional[set]) -> bool:
        if explicit is not None:
            return topic in explicit
        return R.is_default_topic(topic, [i.node_name for i in infos],
                                  mocap_topic=self._params.values.mocap_topic)

    def _wanted_topics(self, graph: Dict[str, List[str]]) -> Dict[str, list]:
        """Return {topic: publisher infos} of the topics to record that have publishers."""
        explicit = self._explicit_topics()
        wanted = {}
        for topic in graph:
            if explicit is not None and topic not in explicit:
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if infos and self._is_selected(topic, infos, explicit):
                wanted[topic] = infos
        return wanted

    def _drop_unselected(self) -> None:
        """After a change of ``topics``/``mocap_topic``: stop recording what is not selected."""
        explicit = self._explicit_topics()
        for topic in list(self._recorded):
            if not self._is_selected(topic, self.get_publishers_info_by_topic(topic), explicit):
                self._intake.destroy_subscription(self._recorded.pop(topic).subscription)
                self.get_logger().info(f'no longer recording {topic}')

    def _update_subscriptions(self) -> None:
        """
        Subscribe to selected topics that have appeared; downgrade QoS where needed.

        A topic whose publishers leave keeps its subscription: they may come back.
        """
        if self._writer is None:
            return
        graph = dict(self.get_topic_names_and_types())
        wanted = self._wanted_topics(graph)
        for topic, infos in wanted.items():
            offers = [offer_from_profile(i.qos_profile) for i in infos]
            rec = self._recorded.get(topic)
            if rec is None:
                hashes = [str(i.topic_type_hash) for i in infos
                          if i.topic_type == graph[topic][0] and i.topic_type_hash.version > 0]
                self._subscribe(topic, graph[topic], offers, type_hash=hashes[0] if hashes else '')
            elif not all(R.request_is_compatible(rec.request, o) for o in offers):
                # A new publisher offers less than we asked for: downgrade (never upgrade,
                # so the subscription does not flap).
                self.get_logger().info(f'{topic}: a new publisher offers weaker QoS; '
                                       're-subscribing to reach it')
                self._intake.destroy_subscription(rec.subscription)
                del self._recorded[topic]
                self._subscribe(topic, graph[topic], rec.offers + offers, add_channel=False,
                                type_hash=rec.type_hash)

    def _subscribe(self, topic: str, types: List[str], offers: List[R.QosOffer], *,
                   add_channel: bool = True, type_hash: str = '') -> None:
        type_name = types[0]
        if len(types) > 1:
            self._warn_once(f'types:{topic}',
                            f'{topic} has several types {types}; recording {type_name}')
        try:
            msg_type = R.import_message(type_name)
        except ImportError as error:
            self._warn_once(f'import:{topic}', f'cannot record {topic}: {error}')
            return
        request = R.adapt_request_to_offers(topic, offers)
        for warning in request.warnings:
            self.get_logger().warning(warning)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST,
                         depth=self._params.values.queue_depth,
                         reliability=_RELIABILITY[request.reliability],
                         durability=_DURABILITY[request.durability])
        with self._lock:
            if self._writer is None:
                return
            rec = _Recorded(None, type_name, offers, request, type_hash, msg_type)
            if add_channel:
                try:
                    self._add_channel(topic, rec)
                except BagWriteError as error:
                    self._fail(error)
                    return
            rec.subscription = self._intake.create_subscription(
                msg_type, topic, _queue_into(rec.pending) if self.public else _never_called,
                qos, raw=True)
            self._recorded[topic] = rec
        self.get_logger().info(f'recording {topic} [{type_name}] '
                               f'({request.reliability}, {request.durability})')

    def _drop_subscriptions(self) -> None:
        for rec in self._recorded.values():
            self._intake.destroy_subscription(rec.subscription)
        self._recorded.clear()

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    # -- parameter snapshots -------------------------------------------------------------
    # All snapshot bookkeeping holds the (reentrant) lock: the response callbacks run in the
    # executor thread while start/stop/split may run in another (bringup), and a response
    # for a snapshot that was cancelled meanwhile is dropped. Only non-blocking rclpy calls
    # (create/destroy_client, call_async) are made under it.
    def _update_snapshots(self) -> None:
        with self._lock:
            if self._writer is None:
                return
            wanted = self._params.values.parameter_nodes
            own = self.get_fully_qualified_name()
            now = time.monotonic_ns()
            for name, namespace in self.get_node_names_and_namespaces():
                fqn = R.fully_qualified(namespace, name)
                if fqn == own or fqn in self._snapshotted or not R.node_matches(fqn, wanted):
                    continue
                self._snapshotted.add(fqn)
                self._snapshots[fqn] = _Snapshot(fqn, self._generation, now)
            timeout_ns = int(self._params.values.snapshot_timeout * 1e9)
            for fqn, snap in list(self._snapshots.items()):
                if now - snap.started_ns > timeout_ns:
                    self.get_logger().warning(
                        f'parameter snapshot of {fqn} given up: no answer from its parameter '
                        f'services within {self._params.values.snapshot_timeout:g} s')
                    self._end_snapshot(fqn)
                elif not snap.requested:
                    self._request_list(snap)
                elif snap.resend is not None and now >= snap.resend_at_ns:
                    snap.resend_gap_ns *= 2
                    snap.resend_at_ns = now + snap.resend_gap_ns
                    snap.resend()

    def _request_list(self, snap: _Snapshot) -> None:
        with self._lock:
            if self._snapshots.get(snap.node_name) is not snap:
                return
            if snap.list_client is None:
                snap.list_client = self.create_client(ListParameters,
                                                      f'{snap.node_name}/list_parameters')
            if not snap.list_client.service_is_ready():
                return  # try again at the next poll
            snap.requested = True
            self._send(snap, lambda: snap.list_client.call_async(ListParameters.Request()),
                       self._on_list_done)

    def _send(self, snap: _Snapshot, call, on_done) -> None:
        """Send a snapshot request now and note it for a resend (under the lock)."""
        def send():
            future = call()
            future.add_done_callback(lambda f, s=snap: on_done(s, f))
        snap.resend = send
        snap.resend_gap_ns = RESEND_FIRST_NS
        snap.resend_at_ns = time.monotonic_ns() + RESEND_FIRST_NS
        send()

    def _on_list_done(self, snap: _Snapshot, future) -> None:
        with self._lock:
            if self._snapshots.get(snap.node_name) is not snap:
                return  # cancelled or superseded (its clients are destroyed)
            if snap.get_client is not None:
                return  # the answer to a resend: the first one was taken
            if future.exception() is not None or future.result() is None:
                self.get_logger().warning(f'list_parameters of {snap.node_name} failed: '
                                          f'{future.exception()}')
                self._end_snapshot(snap.node_name)
                return
            snap.names = sorted(future.result().result.names)
            snap.get_client = self.create_client(GetParameters,
                                                 f'{snap.node_name}/get_parameters')
            # The get service is announced with the list service; a request sent before
            # this new client matched it is lost, and the resend sends it again (the
            # timeout still applies). call_async does not block or run callbacks, so it is
            # safe under the lock.
            request = GetParameters.Request(names=snap.names)
            self._send(snap, lambda: snap.get_client.call_async(request), self._on_get_done)

    def _on_get_done(self, snap: _Snapshot, future) -> None:
        with self._lock:
            if self._snapshots.get(snap.node_name) is not snap:
                return  # cancelled, superseded, or the answer to a resend
            self._end_snapshot(snap.node_name)
            if future.exception() is not None or future.result() is None:
                self.get_logger().warning(f'get_parameters of {snap.node_name} failed: '
                                          f'{future.exception()}')
                return
            values = {name: parameter_value_to_python(value)
                      for name, value in zip(snap.names, future.result().values)}
            if self._writer is None or snap.generation != self._generation:
                return
            time_ns = self._receive_clock.stamp(time.monotonic_ns(), time.time_ns())
            try:
                self._writer.write_metadata(*parameter_snapshot(snap.node_name, values,
                                                                time_ns=time_ns))
            except BagWriteError as error:
                self._fail(error)
                return
        self.get_logger().info(f'parameters of {snap.node_name} stored ({len(values)})')

    def _end_snapshot(self, fqn: str) -> None:
        with self._lock:
            snap = self._snapshots.pop(fqn, None)
            if snap is None:
                return
            clients, snap.list_client, snap.get_client = (
                (snap.list_client, snap.get_client), None, None)
            for client in clients:
                if client is not None:
                    self.destroy_client(client)

    def _cancel_snapshots(self) -> None:
        with self._lock:
            for fqn in list(self._snapshots):
                self._end_snapshot(fqn)

    # -- timers, services, parameters ----------------------------------------------------
    def _on_discovery_timer(self) -> None:
        with self._lock:
            if self._writer is None:
                return
            self._update_subscriptions()
            self._update_snapshots()

    def _on_params(self, old, new, changed) -> None:
        if changed & {'topics', 'mocap_topic'}:
            with self._lock:
                if self._writer is not None:
                    self._drop_unselected()
                    self._update_subscriptions()
        if changed & {'trial_id', 'trial_metadata'}:
            with self._lock:
                if self._writer is not None:
                    try:
                        self._write_trial(self._writer, new)
                    except BagWriteError as error:
                        self._fail(error)

    def _on_start(self, request, response):
        try:
            response.message = str(self.start_recording())
            response.success = True
        except (RecorderError, BagError, OSError) as error:
            response.success, response.message = False, str(error)
        return response

    def _on_stop(self, request, response):
        try:
            response.message = str(self.stop_recording())
            response.success = True
        except RecorderError as error:
            response.success, response.message = False, str(error)
        return response

    def _on_split(self, request, response):
        try:
            _, path = self.split()
            response.success, response.message = True, str(path)
        except (RecorderError, BagError, OSError) as error:
            response.success, response.message = False, str(error)
        return response


def _record(node: 'BagRecorder') -> int:
    if node.autostart:
        node.start_recording()
    rclpy.spin(node)
    return 0


def main(args=None) -> int:
    """Record until Ctrl-C or shutdown; the bag is always closed cleanly on the way out."""
    return run_node(BagRecorder, args, name='bag_recorder', run=_record,
                    errors=[((BagError, OSError), 1, lambda e: f'cannot record: {e}')])


if __name__ == '__main__':
    raise SystemExit(main())
