"""
The QoS model of recorded topics, as rosbag2 has it (Jazzy, ``rosbag2_storage/qos.cpp``).

One model for the recorder (what to request), the bag writer (what to store), metadata.yaml
and the player (what to offer). Plain values, no rclpy:

* the recorder requests *reliable* only if every current publisher offers reliable, and
  *transient local* only if every publisher offers it — the weakest offer wins, so the
  subscription connects to all of them;
* the offers are stored per topic as the YAML text of metadata version 9, the
  ``offered_qos_profiles`` field of the MCAP channel and of ``metadata.yaml``; that text is
  read and written by ``rosbags.rosbag2`` (``parse_qos``, any metadata version; ``dump_qos_v9``);
* the player offers the recorded profile if all recorded offers agree on the policies that
  decide compatibility, otherwise rosbag2's default (reliable, volatile).
"""

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
import yaml

#: rmw's "infinite" duration, as rosbag2 writes it (``sec: 9223372036, nsec: 854775807``).
DURATION_INFINITE_NS = 0x7FFFFFFFFFFFFFFF
_NS_PER_S = 1_000_000_000
# Foxy-era "infinite" values (Fast DDS, Cyclone, Connext) mean infinite too.
_OLD_INFINITE = {(0x7FFFFFFF, 0xFFFFFFFF), (0x7FFFFFFF, 0x7FFFFFFF)}


@dataclass(frozen=True)
class QosOffer:
    """One endpoint's QoS profile as plain values (policy names as rosbag2 writes them)."""

    history: str = 'keep_last'
    depth: int = 10
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline_ns: int = 0               # 0 = unspecified
    lifespan_ns: int = 0
    liveliness: str = 'system_default'
    liveliness_lease_duration_ns: int = 0
    avoid_ros_namespace_conventions: bool = False


#: rosbag2's default profile (``Rosbag2QoS{}``: keep last 10, reliable, volatile).
ROSBAG2_DEFAULT = QosOffer()


@dataclass(frozen=True)
class RequestedQos:
    """What the recorder's subscription asks for, with the reasons for any downgrade."""

    reliability: str
    durability: str
    warnings: tuple[str, ...] = ()


def adapt_request_to_offers(topic: str, offers: Sequence[QosOffer]) -> RequestedQos:
    """
    Choose the subscription's reliability and durability so it matches every publisher.

    As rosbag2: reliable only if all offer reliable, transient local only if all offer it;
    mixed offers fall back to the weaker policy and say what that costs.
    """
    if not offers:
        return RequestedQos(ROSBAG2_DEFAULT.reliability, ROSBAG2_DEFAULT.durability)
    warnings: list[str] = []
    reliability = _agreed(
        [offer.reliability for offer in offers], 'reliable', 'best_effort', warnings,
        f'some, but not all, publishers on {topic} offer reliable: recording it best effort '
        'to reach all of them, so messages of the reliable ones may be dropped')
    durability = _agreed(
        [offer.durability for offer in offers], 'transient_local', 'volatile', warnings,
        f'some, but not all, publishers on {topic} offer transient local: recording it '
        'volatile, so messages published before the recorder joined are not recorded')
    return RequestedQos(reliability, durability, tuple(warnings))


def _agreed(offered: list[str], strong: str, weak: str, warnings: list[str],
            mixed: str) -> str:
    """Take ``strong`` only if every publisher offers it; warn with ``mixed`` if only some do."""
    if all(value == strong for value in offered):
        return strong
    if strong in offered:
        warnings.append(mixed)
    return weak


def request_is_compatible(requested: RequestedQos, offer: QosOffer) -> bool:
    """Return True if a subscription asking ``requested`` connects to a publisher offering it."""
    return not (requested.reliability == 'reliable' and offer.reliability == 'best_effort'
                or requested.durability == 'transient_local' and offer.durability == 'volatile')


def _effectively_same(a: QosOffer, b: QosOffer) -> bool:
    # The policies that decide compatibility; history and lifespan do not (as rosbag2).
    return (a.reliability == b.reliability and a.durability == b.durability
            and a.deadline_ns == b.deadline_ns and a.liveliness == b.liveliness
            and a.liveliness_lease_duration_ns == b.liveliness_lease_duration_ns)


#: History depth the player offers for volatile topics. rosbag2 uses 10; a deeper queue
#: costs nothing at our rates and keeps a burst after a slow start from being overwritten.
PLAYER_DEPTH_VOLATILE = 100
#: For transient local topics the depth is how many messages a late subscriber receives.
PLAYER_DEPTH_LATCHED = 10


def adapt_offer_to_recorded_offers(offers: Sequence[QosOffer]) -> tuple[QosOffer, str]:
    """
    Choose the profile the player offers for one topic, and a warning ('' if none).

    If every recorded offer agrees on the compatibility policies, offer that profile with a
    keep-last history; otherwise rosbag2's default (reliable, volatile).
    """
    if not offers:
        return replace(ROSBAG2_DEFAULT, depth=PLAYER_DEPTH_VOLATILE), ''
    first, warning = offers[0], ''
    if not all(_effectively_same(first, other) for other in offers[1:]):
        first, warning = ROSBAG2_DEFAULT, ('the recorded publishers offered different QoS '
                                           'profiles; offering the default (reliable, volatile)')
    depth = PLAYER_DEPTH_LATCHED if first.durability == 'transient_local' else \
        PLAYER_DEPTH_VOLATILE
    for policy in ('reliability', 'durability', 'liveliness'):
        if getattr(first, policy) in ('unknown', 'best_available'):
            first = replace(first, **{policy: 'system_default'})
    return replace(first, history='keep_last', depth=depth), warning


def _qos(offer: QosOffer) -> Qos:
    def time(ns: int) -> QosTime:
        return QosTime(*divmod(int(ns), _NS_PER_S))
    try:
        return Qos(QosHistory[offer.history.upper()], int(offer.depth),
                   QosReliability[offer.reliability.upper()],
                   QosDurability[offer.durability.upper()], time(offer.deadline_ns),
                   time(offer.lifespan_ns), QosLiveliness[offer.liveliness.upper()],
                   time(offer.liveliness_lease_duration_ns),
                   bool(offer.avoid_ros_namespace_conventions))
    except KeyError as err:
        raise ValueError(f'{offer}: unknown QoS policy {err}') from None


def _offer(qos: Qos) -> QosOffer:
    def ns(time: QosTime) -> int:
        total = int(time.sec) * _NS_PER_S + int(time.nsec)
        if total >= DURATION_INFINITE_NS or (int(time.sec), int(time.nsec)) in _OLD_INFINITE:
            return DURATION_INFINITE_NS
        return total
    return QosOffer(qos.history.name.lower(), int(qos.depth), qos.reliability.name.lower(),
                    qos.durability.name.lower(), ns(qos.deadline), ns(qos.lifespan),
                    qos.liveliness.name.lower(), ns(qos.liveliness_lease_duration),
                    bool(qos.avoid_ros_namespace_conventions))


def offers_as_v9(offers: Sequence[QosOffer]) -> list:
    """Return offers as the list metadata.yaml version 9 holds (``rosbags`` ``dump_qos_v9``)."""
    return dump_qos_v9([_qos(offer) for offer in offers])


#: What an entry lacking a field means (old bags omit some): rosbags needs every field.
_MISSING = offers_as_v9([QosOffer(depth=0)])[0]


def serialize_offers(offers: Sequence[QosOffer]) -> str:
    """Write offers as the YAML text rosbag2 (metadata version 9) stores; none gives ''."""
    if not offers:
        return ''
    return yaml.safe_dump(offers_as_v9(offers), sort_keys=False,
                          default_flow_style=False).rstrip('\n')


def parse_offers(text) -> list[QosOffer]:
    """
    Read rosbag2's ``offered_qos_profiles`` (YAML text of any metadata version, or its list).

    Raises ValueError naming the field at fault for what is not such a list.
    """
    if text is None or (isinstance(text, str) and not text.strip()):
        return []
    data = yaml.safe_load(text) if isinstance(text, str) else text
    if data is None:
        return []
    if not isinstance(data, list):
        raise ValueError(f'offered_qos_profiles: expected a list, got {type(data).__name__}')
    for index, entry in enumerate(data):
        if not isinstance(entry, Mapping):
            raise ValueError(f'offered_qos_profiles[{index}]: expected a mapping, got {entry!r}')
    try:
        return [_offer(q) for q in parse_qos([{**_MISSING, **entry} for entry in data])]
    except (ReaderError, KeyError, TypeError, ValueError) as err:
        raise ValueError(f'offered_qos_profiles: {type(err).__name__}: {err}') from None
