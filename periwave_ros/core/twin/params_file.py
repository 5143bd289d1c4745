"""
Model parameter files: the twin's robot and terrain values, as ``twin_fit`` writes them.

One YAML mapping whose ``twin_params`` key maps parameter names to values: any numeric
field of :class:`periwave_ros.core.twin.model.RobotParams` by its name, any numeric field of
:class:`periwave_ros.core.twin.model.TerrainParams` as ``terrain_NAME``, and the named choices
of RobotParams (``leg_model: rigid``, ``solver_cone``)::

    twin_params:
      tip_friction: 0.62
      pitch_stiffness: 0.081
    fit: {...}          # how they were found (twin_fit); not read here

``twin_sweep --params-file FILE`` applies them to every run (``--set`` still wins) and
``twin --params-file FILE`` builds its robot and terrain with them. Nothing here imports rclpy.
"""

from dataclasses import fields, MISSING
import math
from typing import Any, Dict, Mapping, Tuple

import yaml

SECTION = 'twin_params'
#: other top-level keys a parameter file may carry (provenance, free text): not applied
INFORMATIVE_KEYS = ('fit', 'description', 'search')
#: terrain fields that are not model parameters (the world and its seed are run settings)
TERRAIN_NOT_PARAMS = ('kind', 'seed', 'side')
MAX_FILE_BYTES = 1 << 20


class ParamsFileError(ValueError):
    """A parameter file that cannot be applied; the message names the file and the key."""


def numeric_params() -> Dict[str, Tuple[type, Any]]:
    """Return every numeric model parameter: name -> (int or float, default)."""
    from periwave_ros.core.twin.model import RobotParams, TerrainParams
    out: Dict[str, Tuple[type, Any]] = {}
    for prefix, cls, skip in (('', RobotParams, ()),
                              ('terrain_', TerrainParams, TERRAIN_NOT_PARAMS)):
        for f in fields(cls):
            if f.name in skip or f.default is MISSING:
                continue
            if isinstance(f.default, bool) or not isinstance(f.default, (int, float)):
                continue
            out[prefix + f.name] = (type(f.default), f.default)
    return out


def choice_params() -> Dict[str, str]:
    """Return every model parameter that is a named choice (``leg_model``): name -> default."""
    from periwave_ros.core.twin.model import RobotParams
    return {f.name: f.default for f in fields(RobotParams)
            if f.default is not MISSING and isinstance(f.default, str)}


def check_params(values: Mapping[str, Any], source: str = 'parameters') -> Dict[str, Any]:
    """Check names and values (known, numeric, finite, an int where it counts; or a choice)."""
    known = numeric_params()
    choices = choice_params()
    out: Dict[str, Any] = {}
    for name, value in values.items():
        if name in choices:  # the model checks the word itself (RobotParams: ModelError)
            if not isinstance(value, str):
                raise ParamsFileError(f'{source}: {name} = {value!r}: expected a word '
                                      f'(default {choices[name]!r})')
            out[name] = value
            continue
        if name not in known:
            raise ParamsFileError(f'{source}: {name!r} is not a model parameter; '
                                  'known: ' + ', '.join(sorted(set(known) | set(choices))))
        kind, _ = known[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamsFileError(f'{source}: {name} = {value!r}: expected a number')
        if not math.isfinite(value):
            raise ParamsFileError(f'{source}: {name} = {value!r}: must be finite')
        if kind is int:
            if float(value) != int(value):
                raise ParamsFileError(f'{source}: {name} = {value!r}: expected an integer')
            value = int(value)
        else:
            value = float(value)
        out[name] = value
    return out


def load(path: str) -> Dict[str, Any]:
    """Read a parameter file; return its checked ``twin_params`` (name -> number)."""
    try:
        with open(path, 'rb') as handle:
            raw = handle.read(MAX_FILE_BYTES + 1)
    except OSError as error:
        raise ParamsFileError(f'{path}: {error.strerror or error}') from None
    if len(raw) > MAX_FILE_BYTES:
        raise ParamsFileError(f'{path}: larger than {MAX_FILE_BYTES} bytes')
    try:
        data = yaml.safe_load(raw.decode('utf-8'))
    except UnicodeDecodeError:
        raise ParamsFileError(f'{path}: not UTF-8 text') from None
    except yaml.YAMLError as error:
        raise ParamsFileError(f'{path}: not YAML ({error})') from None
    if not isinstance(data, dict) or not isinstance(data.get(SECTION), dict):
        raise ParamsFileError(f'{path}: expected a mapping with a {SECTION!r} mapping '
                              '(name: value)')
    unknown = sorted(set(data) - {SECTION} - set(INFORMATIVE_KEYS))
    if unknown:
        raise ParamsFileError(f'{path}: unknown top-level key {unknown[0]!r}; known: '
                              + ', '.join((SECTION,) + INFORMATIVE_KEYS))
    return check_params(data[SECTION], path)


def split(values: Mapping[str, Any]) -> Tuple[Dict[str, Any], Dict[str, Any]]:
    """Return (RobotParams keywords, TerrainParams keywords) of checked parameters."""
    robot = {k: v for k, v in values.items() if not k.startswith('terrain_')}
    terrain = {k[len('terrain_'):]: v for k, v in values.items() if k.startswith('terrain_')}
    return robot, terrain


def dump(values: Mapping[str, Any], extra: Mapping[str, Any]) -> str:
    """Return the text of a parameter file: ``twin_params`` and informative sections."""
    data = {SECTION: {k: (float(v) if isinstance(v, float) else v) for k, v in values.items()}}
    data.update(extra)
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=False)
