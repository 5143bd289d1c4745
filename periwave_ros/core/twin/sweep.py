"""
Offline sweeps on the twin: a protocol's grid, run on a process pool or a Dask cluster.

A protocol (YAML) gives ``fixed`` settings, a ``grid`` of lists (every combination is run),
``repeats``, ``cycles`` and a ``seed``. Run ``r`` of a setting uses seed ``seed + r`` (the
rugose terrain; flat and step runs are deterministic, so their repeats agree exactly). Every
run is a pure function of its setting (:func:`periwave_ros.core.twin.offline.run_setting`),
so a pool and a cluster give the same numbers, in the plan's order.

Until the trials issue's protocol loader is merged this module reads that subset of keys;
anything else is refused by name.
"""

import csv
from dataclasses import fields
import hashlib
from itertools import product
import json
import math
import os
import signal
import socket
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence
from urllib.parse import urlsplit

from periwave_ros.core.twin.offline import MEASURED_KEYS, run_setting, SettingError
import yaml

#: exit status of a twin tool stopped by a signal (as a shell reports it)
SIGNAL_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}


class TermStop(KeyboardInterrupt):
    """SIGTERM, raised in the main thread as Ctrl-C is (the same clean stop)."""


def raise_term_stop(signum, frame):
    """Turn SIGTERM into :class:`TermStop` (``signal.signal(signal.SIGTERM, ...)``)."""
    raise TermStop('stopped by SIGTERM')


PROTOCOL_KEYS = ('name', 'description', 'fixed', 'grid', 'repeats', 'cycles', 'seed', 'world')
TIMING_KEYS = ('wall_time_s', 'real_time_factor')
#: gait parameters of a trials protocol that the offline twin plays (the rate limits only
#: shape live changes, which an offline run has none of)
TRIAL_GAIT_KEYS = ('phi', 'a_vert_deg', 'delta_l', 'l_ext', 'k', 'frequency', 'cycles',
                   'ramp_time')
LIVE_ONLY_KEYS = ('phi_rate_max', 'a_vert_rate_max_deg', 'delta_l_rate_max', 'l_ext_rate_max',
                  'k_rate_max', 'frequency_rate_max', 'apply_at_cycle_boundary',
                  'pause_on_bridge_fault', 'autostart')
CSV_SKIP = ('cycle_boundaries',)
SUMMARY_VALUES = ('bl_per_cycle', 'displacement_m', 'climbed', 'pitch_amplitude_got_deg',
                  'length_amplitude_got_m', 'slack_fraction')
BOOKKEEPING_KEYS = ('setting_index', 'repeat', 'trial_index')
#: the journal of finished runs in an output directory (one JSON line per run, written as
#: each run finishes): what ``--resume`` reads, and what survives a Ctrl-C or a kill
JOURNAL = 'sweep_runs.jsonl'
#: the state of the sweep in an output directory: complete or partial, runs done of planned
STATE = 'sweep_state.json'
STATUS_COLUMN = 'sweep_status'
DASK_PROTOCOLS = ('tcp', 'tls', 'inproc', 'ucx', 'ws', 'wss')


class ProtocolError(ValueError):
    """A protocol that cannot be run; the message names the key and the value."""


def load_protocol(path: str) -> Dict[str, Any]:
    """Read a protocol YAML file into a dict (checked by :func:`plan`)."""
    try:
        with open(path, encoding='utf-8') as handle:
            data = yaml.safe_load(handle)
    except OSError as error:
        raise ProtocolError(f'protocol {path!r}: {error.strerror}') from None
    except yaml.YAMLError as error:
        raise ProtocolError(f'protocol {path!r}: not YAML ({error})') from None
    if not isinstance(data, dict):
        raise ProtocolError(f'protocol {path!r}: expected a mapping at the top level')
    return data


def plan(protocol: Mapping[str, Any], *, world: Optional[str] = None,
         overrides: Optional[Mapping[str, Any]] = None) -> List[Dict[str, Any]]:
    """Expand a protocol into one setting per run, in order (grid, then repeats)."""
    unknown = sorted(set(protocol) - set(PROTOCOL_KEYS))
    if unknown:
        raise ProtocolError(f'unknown protocol key {unknown[0]!r}; known: '
                            + ', '.join(PROTOCOL_KEYS))
    fixed = dict(protocol.get('fixed') or {})
    grid = dict(protocol.get('grid') or {})
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ProtocolError(f'grid.{key} = {values!r}: expected a non-empty list')
    repeats = protocol.get('repeats', 1)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ProtocolError(f'repeats = {repeats!r}: expected an integer >= 1')
    seed = protocol.get('seed', 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ProtocolError(f'seed = {seed!r}: expected an integer')
    base = dict(fixed)
    base['cycles'] = protocol.get('cycles', base.get('cycles', 1))
    if protocol.get('world') is not None:
        base['world'] = protocol['world']
    if world is not None:
        base['world'] = world
    base.update(overrides or {})
    keys = list(grid)
    runs = []
    for point, values in enumerate(product(*(grid[k] for k in keys))):
        for repeat in range(repeats):
            setting = dict(base)
            setting.update(zip(keys, values))
            setting['seed'] = seed + repeat
            setting['setting_index'] = point
            setting['repeat'] = repeat
            runs.append(setting)
    return runs


def plan_trials(protocol, *, world: Optional[str] = None,
                overrides: Optional[Mapping[str, Any]] = None) -> List[Dict[str, Any]]:
    """Expand a trials protocol (:mod:`periwave_ros.core.protocol`) into twin runs, in order."""
    runs = []
    for trial in protocol.trials():
        gait = trial.gait_values
        unknown = sorted(set(gait) - set(TRIAL_GAIT_KEYS) - set(LIVE_ONLY_KEYS))
        if unknown:
            raise ProtocolError(f'{protocol.name}: gait parameter {unknown[0]!r} '
                                f'(= {gait[unknown[0]]!r}) is not played by the offline twin')
        setting = {k: v for k, v in gait.items() if k in TRIAL_GAIT_KEYS}
        if world is not None:
            setting['world'] = world
        setting.update(overrides or {})
        setting['seed'] = protocol.seed + trial.repeat - 1
        setting['setting_index'] = trial.setting_index
        setting['repeat'] = trial.repeat - 1
        setting['trial_index'] = trial.index
        runs.append(setting)
    return runs


def run_one(setting: Mapping[str, Any], render_root: str = '') -> Dict[str, Any]:
    """Run one planned setting (bookkeeping keys pass through to the result)."""
    bookkeeping = {k: setting[k] for k in ('setting_index', 'repeat', 'trial_index')
                   if k in setting}
    physics = {k: v for k, v in setting.items() if k not in bookkeeping}
    render_dir = ''
    if render_root:
        render_dir = os.path.join(render_root, f'setting{bookkeeping.get("setting_index", 0)}'
                                               f'_repeat{bookkeeping.get("repeat", 0)}')
    try:
        result = run_setting(physics, render_dir=render_dir)
    except (SettingError, ValueError) as error:
        raise ProtocolError(f'setting {bookkeeping.get("setting_index")}: {error}') from None
    result.update(bookkeeping)
    return result


def parse_value(text: str, name: str = 'value') -> Any:
    """
    Read one ``--set KEY=VALUE`` value: a number as a number, else YAML (a list, a word).

    ``1e-5`` is a float here (YAML 1.1 reads it as a string); ``nan`` and ``inf`` are refused
    by name, as non-finite values describe no robot.
    """
    stripped = text.strip()
    for kind in (int, float):
        try:
            value = kind(stripped)
        except ValueError:
            continue
        if not math.isfinite(value):
            raise ProtocolError(f'{name} = {text}: must be a finite number')
        return value
    try:
        value = yaml.safe_load(stripped)
    except yaml.YAMLError:
        return stripped
    check_finite(name, value)
    return value


def check_finite(name: str, value: Any) -> None:
    """Refuse a non-finite number (also inside a list) by name."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ProtocolError(f'{name} = {value!r}: must be a finite number')
    if isinstance(value, (list, tuple)):
        for item in value:
            check_finite(name, item)


def _physics(setting: Mapping[str, Any]) -> Dict[str, Any]:
    return {k: v for k, v in setting.items() if k not in BOOKKEEPING_KEYS}


def _check_types(physics: Mapping[str, Any]) -> None:
    """Numbers where the model wants numbers (an int where it counts), all finite."""
    from periwave_ros.core.twin.model import RobotParams, TerrainParams
    kinds = {f.name: f.type for f in fields(RobotParams)}
    kinds.update({f'terrain_{f.name}': f.type for f in fields(TerrainParams)})
    for key, value in physics.items():
        check_finite(key, value)
        kind = kinds.get(key)
        if kind in (int, 'int') and (isinstance(value, bool) or not isinstance(value, int)):
            raise ProtocolError(f'{key} = {value!r}: expected an integer')
        if kind in (float, 'float') and (isinstance(value, bool)
                                         or not isinstance(value, (int, float))):
            raise ProtocolError(f'{key} = {value!r}: expected a number')


def check(runs: Sequence[Mapping[str, Any]]) -> None:
    """
    Refuse a plan whose settings the twin cannot run, before anything runs.

    Each setting is split as the run splits it, the robot's joints are matched against the
    gait's, and each distinct robot and terrain is built into a MuJoCo model, as the run
    will build it: what passes here does not fail at the start of a run.
    """
    from periwave_ros.core.twin import offline
    from periwave_ros.core.twin.model import ModelError
    built = set()
    for setting in runs:
        physics = _physics(setting)
        where = f'setting {setting.get("setting_index")}'
        try:
            _check_types(physics)
            values, robot, terrain, wave = offline._split(physics)
            if robot.num_joints != wave.num_joints:
                raise ProtocolError(
                    f'num_modules = {robot.num_modules}: the gait drives '
                    f'{wave.num_joints} joints ({wave.num_joints + 1} modules: the gait '
                    'parameter num_joints)')
            key = (repr(robot), repr(terrain))
            if key not in built:
                from periwave_ros.core.twin.sim import TwinSim
                TwinSim(robot, terrain)
                built.add(key)
        except ProtocolError as error:
            raise ProtocolError(f'{where}: {error}') from None
        except (SettingError, ModelError, ValueError, TypeError) as error:
            raise ProtocolError(f'{where}: {error}') from None


def check_scheduler(address: str, timeout_s: float = 5.0) -> None:
    """
    Refuse a Dask scheduler address that is malformed or where nothing listens, quickly.

    ``tcp://HOST:PORT`` (or another Dask protocol); for tcp and tls the port is tried with a
    plain socket first, so a refused connection is said at once, not after Dask's 30 s.
    """
    parts = urlsplit(address)
    if parts.scheme not in DASK_PROTOCOLS or not parts.netloc:
        raise ProtocolError(f'--scheduler {address!r}: expected tcp://HOST:PORT (a Dask '
                            'scheduler address)')
    if parts.scheme not in ('tcp', 'tls'):
        return
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise ProtocolError(f'--scheduler {address!r}: expected tcp://HOST:PORT with a port '
                            'number 1-65535')
    try:
        with socket.create_connection((parts.hostname, port), timeout=timeout_s):
            pass
    except OSError as error:
        reason = error.strerror or str(error) or type(error).__name__
        raise ProtocolError(f'--scheduler {address}: cannot connect ({reason})') from None


def connect(address: str, timeout_s: float = 10.0):
    """Return a Dask client of ``address`` (checked first); ProtocolError if it cannot."""
    check_scheduler(address, timeout_s)
    from dask.distributed import Client
    try:
        return Client(address, timeout=timeout_s)
    except (OSError, TimeoutError, ValueError) as error:
        raise ProtocolError(f'--scheduler {address}: cannot connect ({error})') from None


def check_output_dir(path: str, option: str = '--out', *, create: bool = False) -> None:
    """
    Refuse an output directory that cannot be written (under a file, read-only), by name.

    Without ``create`` nothing is made (``--check``); with it the directory is made and a
    probe file written and removed, so a read-only mount is found before any run.
    """
    if not path:
        raise ProtocolError(f'{option}: an empty path')
    target = os.path.abspath(path)
    if os.path.exists(target) and not os.path.isdir(target):
        raise ProtocolError(f'{option} {path}: exists and is not a directory')
    parent = target
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ProtocolError(f'{option} {path}: {parent} is a file, not a directory')
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ProtocolError(f'{option} {path}: {parent} is not writable')
    if not create:
        return
    probe = os.path.join(target, f'.write_probe_{os.getpid()}')
    try:
        os.makedirs(target, exist_ok=True)
        with open(probe, 'w', encoding='utf-8') as handle:
            handle.write('')
        os.remove(probe)
    except OSError as error:
        raise ProtocolError(f'{option} {path}: cannot write there '
                            f'({error.strerror or error})') from None


class Interrupted(Exception):
    """A sweep stopped by Ctrl-C or SIGTERM; ``done`` holds the finished runs by plan index."""

    def __init__(self, done: Dict[int, Dict[str, Any]], total: int, reason: str):
        super().__init__(f'{reason}: {len(done)} of {total} runs finished')
        self.done = done
        self.total = total
        self.reason = reason


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _worker_init() -> None:
    """
    In each pool worker: leave Ctrl-C to the sweep, and end with it.

    Ctrl-C reaches every process of the terminal's group; the sweep itself stops its
    workers (a worker's own KeyboardInterrupt would print a traceback per worker). If the
    sweep is killed outright, the kernel sends the worker SIGTERM (PR_SET_PDEATHSIG).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        import ctypes
        import ctypes.util
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6', use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1:  # the sweep died before prctl
        os._exit(1)


class Runner:
    """
    Where runs are computed: in this process, on a local process pool, or on a Dask client.

    One runner serves many :meth:`run_all` calls (a fit's batches) without restarting its
    workers. A Ctrl-C or SIGTERM during :meth:`run_all` ends the workers and raises
    :class:`Interrupted` with the runs that finished. Results come back in the order given,
    whatever the order they finished in, so every backend gives the same list.
    """

    def __init__(self, workers: int = 1, client=None, render_root: str = ''):
        self.workers = workers
        self.client = client
        self.render_root = render_root
        self._pool = None

    def __enter__(self) -> 'Runner':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _ensure_pool(self):
        if self._pool is None:
            from concurrent.futures import ProcessPoolExecutor
            import multiprocessing
            # spawn, not Linux's default fork: a fork of a process with threads (a ROS
            # node's DDS threads, a test run's) can deadlock in the child
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context('spawn'),
                initializer=_worker_init)
        return self._pool

    def close(self, *, kill: bool = False) -> None:
        """Stop the pool's workers (at once with ``kill``: a computing run is abandoned)."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if kill:
            processes = list((getattr(pool, '_processes', None) or {}).values())
            for process in processes:
                if process.is_alive():
                    process.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            for process in processes:
                process.join(timeout=5.0)
                if process.is_alive():
                    process.kill()
        else:
            pool.shutdown(wait=True)

    def run_all(self, runs: Sequence[Mapping[str, Any]], func: Optional[Callable] = None,
                progress: Optional[Callable[[int, int], None]] = None,
                on_result: Optional[Callable[[int, Dict[str, Any]], None]] = None,
                ) -> List[Dict[str, Any]]:
        """Run ``func`` (default :func:`run_one`) on every setting; results in that order."""
        func = func or run_one
        done: Dict[int, Dict[str, Any]] = {}
        total = len(runs)

        def finished(index, result):
            done[index] = result
            if on_result:
                on_result(index, result)
            if progress:
                progress(len(done), total)

        try:
            if self.client is not None:
                self._map_dask(runs, func, finished)
            elif self.workers <= 1:
                for index, setting in enumerate(runs):
                    finished(index, func(setting, self.render_root))
            else:
                self._map_pool(runs, func, finished)
        except KeyboardInterrupt as stop:
            self.close(kill=True)
            raise Interrupted(done, total, str(stop) or 'interrupted (Ctrl-C)') from None
        return [done[i] for i in range(total)]

    def _map_pool(self, runs, func, finished) -> None:
        from concurrent.futures import FIRST_COMPLETED, wait
        pool = self._ensure_pool()
        futures = {pool.submit(func, setting, self.render_root): index
                   for index, setting in enumerate(runs)}
        pending = set(futures)
        while pending:
            # a timeout, so that a signal's handler runs within a second
            ready, pending = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for future in sorted(ready, key=futures.get):
                finished(futures[future], future.result())

    def _map_dask(self, runs, func, finished) -> None:
        from dask.distributed import as_completed
        futures = self.client.map(func, list(runs), [self.render_root] * len(runs),
                                  pure=False)
        index = {future.key: i for i, future in enumerate(futures)}
        try:
            for future in as_completed(futures):
                finished(index[future.key], future.result())
        except KeyboardInterrupt:
            self.client.cancel(futures)
            raise


def run_pool(runs: Sequence[Mapping[str, Any]], workers: int,
             progress: Optional[Callable[[int, int], None]] = None,
             render_root: str = '') -> List[Dict[str, Any]]:
    """Run on a local process pool of ``workers`` processes; results in plan order."""
    with Runner(workers, render_root=render_root) as runner:
        return runner.run_all(runs, progress=progress)


def run_dask(runs: Sequence[Mapping[str, Any]], client) -> List[Dict[str, Any]]:
    """Run on a Dask distributed ``client``; results in plan order."""
    return Runner(client=client).run_all(runs)


# -- the journal of finished runs: partial outputs and --resume ---------------------------

def run_key(setting: Mapping[str, Any]) -> str:
    """Return a fingerprint of a planned run (its whole setting, bookkeeping included)."""
    text = json.dumps(dict(setting), sort_keys=True, default=str)
    return hashlib.sha256(text.encode('utf-8')).hexdigest()[:16]


class Journal:
    """Finished runs of a sweep, one JSON line each, appended (and flushed) as they finish."""

    def __init__(self, out_dir: str):
        self.path = os.path.join(out_dir, JOURNAL)
        self._handle = None

    def read(self) -> Dict[str, Dict[str, Any]]:
        """Return the finished runs recorded so far, by run key (a torn last line skipped)."""
        found: Dict[str, Dict[str, Any]] = {}
        try:
            with open(self.path, encoding='utf-8') as handle:
                for line in handle:
                    try:
                        entry = json.loads(line)
                        found[entry['key']] = entry['row']
                    except (ValueError, KeyError, TypeError):
                        continue
        except FileNotFoundError:
            pass
        return found

    def start(self, keep: Mapping[str, Mapping[str, Any]]) -> None:
        """Begin a journal holding ``keep`` (the runs a resume carries over)."""
        os.makedirs(os.path.dirname(self.path) or '.', exist_ok=True)
        self._handle = open(self.path, 'w', encoding='utf-8')
        for key, row in keep.items():
            self.add(key, row)

    def add(self, key: str, row: Mapping[str, Any]) -> None:
        """Record one finished run."""
        self._handle.write(json.dumps({'key': key, 'row': row}, default=_jsonable) + '\n')
        self._handle.flush()

    def close(self) -> None:
        """Close the file (the lines are already on disk)."""
        if self._handle is not None:
            self._handle.close()
            self._handle = None


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple):
        return list(value)
    if hasattr(value, 'item'):  # a numpy scalar
        return value.item()
    return str(value)


def read_state(out_dir: str) -> Optional[Dict[str, Any]]:
    """Return the sweep state of an output directory (None if it has none)."""
    try:
        with open(os.path.join(out_dir, STATE), encoding='utf-8') as handle:
            return json.load(handle)
    except (OSError, ValueError):
        return None


def write_state(out_dir: str, *, done: int, total: int, reason: str = '',
                resume_command: str = '') -> str:
    """Write ``sweep_state.json``: complete or partial, and how to finish it."""
    state = {'status': 'complete' if done == total else 'partial', 'runs_done': done,
             'runs_planned': total}
    if reason:
        state['stopped_by'] = reason
    if resume_command and done < total:
        state['resume'] = resume_command
    path = os.path.join(out_dir, STATE)
    with open(path, 'w', encoding='utf-8') as handle:
        json.dump(state, handle, indent=1)
        handle.write('\n')
    return path


def comparable(result: Mapping[str, Any]) -> Dict[str, Any]:
    """Return a result without its wall-clock figures (what must agree between runners)."""
    return {k: (None if isinstance(v, float) and math.isnan(v) else v)
            for k, v in result.items() if k not in TIMING_KEYS}


def trial_results(protocol, rows: Sequence[Mapping[str, Any]]):
    """Turn twin runs of a trials protocol into :class:`analysis.TrialResult` objects."""
    import numpy as np
    from periwave_ros.core import analysis
    from periwave_ros.core.protocol import trial_metadata
    trials = {t.index: t for t in protocol.trials()}
    results = []
    for row in rows:
        trial = trials[row['trial_index']]
        outcome = ''
        if protocol.outcome == 'success_failure':
            outcome = 'success' if row['climbed'] else 'failure'
        record = trial_metadata(protocol, trial, status='complete', outcome=outcome,
                                notes=f'digital twin ({row["world"]} world, seed '
                                      f'{row["seed"]}, cord_model {row["cord_model"]})')
        params = {k: row[k] for k in analysis.REPORTED if k in row}
        bounds = row['cycle_boundaries'][:int(row['cycles']) + 1]
        heading = (math.cos(row['start_heading']), math.sin(row['start_heading']))
        points = np.array([[x, y] for _, x, y in bounds])
        along = points @ np.array(heading)
        motion = None
        excluded = ''
        if len(bounds) >= 2:
            motion = analysis.Motion(
                cycles_counted=len(bounds) - 1, first_cycle=0,
                displacement=float(along[-1] - along[0]),
                per_cycle=[float(v) for v in np.diff(along)], heading=heading,
                start_time=bounds[0][0], end_time=bounds[-1][0],
                curve_t=np.array([t for t, _, _ in bounds]) - bounds[0][0],
                curve_d=along - along[0])
        else:
            excluded = 'fewer than one whole cycle'
        results.append(analysis.TrialResult(
            bag=f'twin:{protocol.name}/t{trial.index:03d}', record=record, params=params,
            motion=motion, body_length=protocol.body_length, excluded=excluded))
    return results


def _columns(rows: Iterable[Mapping[str, Any]]) -> List[str]:
    columns: List[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    return columns


def write_trials(rows: Sequence[Mapping[str, Any]], path: str) -> None:
    """Write one row per run (the cycle-boundary track stays out)."""
    rows = [{k: v for k, v in row.items() if k not in CSV_SKIP} for row in rows]
    columns = _columns(rows)
    with open(path, 'w', newline='', encoding='utf-8') as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow(row)


def summarize(rows: Sequence[Mapping[str, Any]]) -> List[Dict[str, Any]]:
    """Per setting: its parameters, n, and mean and std of the measured values."""
    groups: Dict[int, List[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault(int(row.get('setting_index', 0)), []).append(row)
    out = []
    skip = set(MEASURED_KEYS) | {'repeat', 'seed', 'trial_index'}
    for index in sorted(groups):
        group = groups[index]
        summary = {k: v for k, v in group[0].items() if k not in skip}
        summary['twin_cords'] = group[0].get('twin_cords')
        summary['n'] = len(group)
        for key in SUMMARY_VALUES:
            values = [float(r[key]) for r in group if key in r]
            if not values:
                continue
            mean = sum(values) / len(values)
            var = (sum((v - mean) ** 2 for v in values) / (len(values) - 1)
                   if len(values) > 1 else 0.0)
            name = 'climb_probability' if key == 'climbed' else key
            summary[f'{name}_mean' if key != 'climbed' else name] = mean
            if key != 'climbed':
                summary[f'{name}_std'] = math.sqrt(var)
        out.append(summary)
    return out


def write_outputs(rows: Sequence[Mapping[str, Any]], out_dir: str,
                  protocol=None, *, partial: str = '') -> List[str]:
    """
    Write the outputs into ``out_dir``; return the paths.

    With a trials protocol: ``analyze``'s own trials.csv, summary.csv, figures and report.md
    (:func:`periwave_ros.core.analysis.write_outputs`), plus twin_runs.csv and
    twin_summary.csv with what only the twin measures (achieved pitch and length, tensions,
    timing). Without one: trials.csv and summary.csv of the twin's rows.

    ``partial`` (e.g. ``'5 of 8 runs: stopped by Ctrl-C'``): the rows are those of a sweep
    that stopped early. The twin's files then carry ``sweep_status = partial`` on every row
    and report.md says so at the top.
    """
    os.makedirs(out_dir, exist_ok=True)
    status = 'partial' if partial else 'complete'
    marked = [dict(row, **{STATUS_COLUMN: status}) for row in rows]
    summary_rows = [dict(row, **{STATUS_COLUMN: status}) for row in summarize(rows)]
    if protocol is None:
        trials = os.path.join(out_dir, 'trials.csv')
        summary = os.path.join(out_dir, 'summary.csv')
        write_trials(marked, trials)
        write_trials(summary_rows, summary)
        return [trials, summary]
    from periwave_ros.core import analysis
    written = analysis.write_outputs(trial_results(protocol, rows), out_dir)
    report = os.path.join(out_dir, 'report.md')
    if partial:
        _mark_report(report, partial)
    runs = os.path.join(out_dir, 'twin_runs.csv')
    summary = os.path.join(out_dir, 'twin_summary.csv')
    write_trials(marked, runs)
    write_trials(summary_rows, summary)
    return ([os.path.join(out_dir, name) for name in ('trials.csv', 'summary.csv', 'report.md')]
            + [str(f) for f in written['figures']] + [runs, summary])


def _mark_report(path: str, partial: str) -> None:
    """Put a PARTIAL notice under report.md's title."""
    with open(path, encoding='utf-8') as handle:
        lines = handle.read().split('\n')
    notice = (f'**PARTIAL: {partial}.** The tables and figures below hold only the runs '
              'that finished; `twin_sweep ... --resume` runs the rest.')
    at = 1 if lines and lines[0].startswith('#') else 0
    lines[at:at] = ['', notice]
    with open(path, 'w', encoding='utf-8') as handle:
        handle.write('\n'.join(lines))
