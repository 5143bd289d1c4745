"""
Rooms by domain (issue 22, item 5): move core/ and the node modules into sub-packages.

Not applied yet: it was tested on a copy of main (linters, docs, packaging, protocol, ros_args
and launch tests passed after it), but the whole suite has not run on the moved tree. After a
run, check the code map it writes (the new twin modules fit, optimize, search, params_file and
fit_report, and core/bridge/'s system, loop, bring_up and services, are not in its rows).

Run from the repository root on a clean tree (whatever main is then)::

    python3 scripts/rooms.py --dry-run      # the plan and the report, nothing changed
    python3 scripts/rooms.py                # git mv, __init__.py files, every reference
    python3 scripts/rooms.py --readme-code-map   # also replace README's "## Code map"
    python3 scripts/rooms.py --print-code-map    # only print the new code map

What it does, deterministically (re-running it on a moved tree changes nothing, and fixes
references to old module paths that were merged in since):

1. ``git mv`` each module of :data:`CORE_ROOMS` (``periwave_ros/core/<m>.py`` ->
   ``periwave_ros/core/<room>/<m>.py``) and of :data:`NODE_ROOMS` (``periwave_ros/<m>.py`` ->
   ``periwave_ros/<room>/<m>.py``); module names are kept, so every name a module binds stays.
   A module of the tables that is not there is reported; a module that is not in the tables
   is left in place and listed loudly at the end.
2. Creates each room's ``__init__.py`` (a one-line docstring) unless it exists.
3. Rewrites every reference in periwave_ros/, test/, benchmarks/, scripts/, launch/, docs/,
   msg_docs/, params/, README.md and setup.py: ``from``/``import`` statements (split across
   rooms, parenthesised forms, relative imports recomputed for the module's new package),
   dotted names anywhere (mock targets, ``-m`` paths, setup.py entry points), ``core.<m>``
   and ``core/<m>.py`` / ``periwave_ros/<m>.py`` paths in strings, comments and Markdown,
   ``Path(__file__).parents[N]`` in a moved module. Module-level import blocks it changed are
   re-sorted (flake8-import-order, Google style); lines it made longer than 99 columns are
   wrapped (comments and docstrings re-flowed, code split after a comma inside brackets).
4. Regenerates the generated docs (``scripts/regenerate_docs.py``: a path in their header
   moved) and reports what it could not rewrite (dynamic module names such as
   ``f'periwave_ros.{module}'``, lines it could not wrap).

The tables to edit: :data:`CORE_ROOMS` and :data:`NODE_ROOMS` (a module that is new on main
goes into one of their lists, then re-run), :data:`NODE_FSTRING` (dynamic module names) and
:data:`TEXT_FIXUPS` (lines no rule can wrap). Check after a run: ``git status``, the
sections in capitals of the report, then test/test_linters.py, test/test_docs.py and the
suite. The README code map for the new layout is :data:`CODE_MAP` (``--print-code-map``;
``--readme-code-map`` puts it in place of README's section).
"""

import argparse
import ast
import collections
import io
import os
import re
import subprocess
import sys
import tokenize
from typing import Dict, List, Optional, Tuple

PACKAGE = 'periwave_ros'
MAX_COLUMNS = 99

# room -> (its __init__ docstring, the modules it holds)
CORE_ROOMS = {
    'bus': ('The Dynamixel bus: Protocol 2.0, the control table, the SDK client, the virtual bus.',
            ['control_table', 'dxl_bus', 'vbus_framing', 'vbus_axis', 'virtual_bus',
             'commissioning']),
    'bridge': ("The bridge's logic without ROS: states, goals, motors, parameters, timing.",
               ['bridge_core', 'bridge_diagnostics', 'bridge_logic', 'bridge_params', 'goals',
                'motors', 'calibration', 'slow_poll', 'cycle_stats', 'realtime']),
    'gait': ('The gait (paper Eq. 1-2), the cords (Eq. 3), the kinematics, what is feasible.',
             ['gait', 'cables', 'kinematics', 'feasibility', 'config']),
    'trials': ('Trials: protocols, motion capture, tracking error and the analysis.',
               ['protocol', 'mocap', 'analysis', 'tracking', 'quality', 'stats']),
    'bag': ('MCAP bags in rosbag2 layout, and the recorder and player helpers.',
            ['recording', 'topic_selection', 'clocks']),
    'parameters': ('Parameter specifications, their checks, and the documentation registry.',
                   ['params', 'param_docs']),
}

NODE_ROOMS = {
    'bus': ('The bus executables: virtual servos and commissioning.',
            ['virtual_servos', 'servo_setup']),
    'bridge': ('The dynamixel_bridge node and its goal intake.',
               ['dynamixel_bridge', 'thread_intake']),
    'gait': ('The gait_generator and cable_kinematics nodes.',
             ['gait_generator', 'cable_kinematics']),
    'bag': ('The bag nodes and tool: recorder, player, bag_tool.',
            ['bag_recorder', 'bag_player', 'bag_tool']),
    'trials': ('Running trials and analysing them: trial_runner, analyze.',
               ['trial_runner', 'analyze']),
    'twin': ('The digital twin on ROS and its offline tools: sweeps, fits, gait search.',
             ['twin', 'twin_sweep', 'twin_fit', 'gait_search']),
    'view': ('The live view: robot markers and the Foxglove WebSocket server.',
             ['robot_markers', 'foxglove_live']),
    'stack': ('The whole stack: bringup, the launch plan and its shield.',
              ['bringup', 'launch_plan', 'launch_shield']),
    'ros': ('The ROS plumbing every node shares: main(), parameters, the graph, QoS.',
            ['ros_main', 'ros_params', 'ros_graph', 'qos', 'rclpy_take']),
}

# where references are rewritten (git-tracked files below these)
TARGETS = ['periwave_ros', 'test', 'benchmarks', 'scripts', 'launch', 'docs', 'msg_docs',
           'params', 'README.md', 'setup.py']
TEXT_SUFFIXES = ('.md', '.yaml', '.yml', '.txt', '.rst', '.cfg', '.json')
SELF = os.path.join('scripts', 'rooms.py')

# a dynamic module name of an executable, f'periwave_ros.{name}', becomes NODE_MODULES[name]
# (a table of the moved node modules this script writes into the file, after its imports)
NODE_FSTRING = re.compile(r"f'periwave_ros\.\{([^{}']+)\}'")
# lines the rewrite would make too long and no rule can wrap: (file, old text, new text)
TEXT_FIXUPS = [
    ('periwave_ros/core/twin/sweep.py',
     '"""Expand a trials protocol (:mod:`periwave_ros.core.trials.protocol`)',
     '"""Expand a protocol (:mod:`periwave_ros.core.trials.protocol`)'),
]
DYNAMIC = re.compile(r"periwave_ros\.(core\.)?\{|'periwave_ros\.(core\.)?'\s*\+")

CODE_MAP_HEAD = """\
## Code map

Executables are thin node modules in `periwave_ros/<room>/`. What they do lives in
`periwave_ros/core/<room>/`, which never imports rclpy and is tested with plain pytest. The
rooms mirror each other: `core/gait/` holds the gait, `gait/` its nodes, and so on. The
executables keep their names (`ros2 run periwave_ros bringup`).

| you want to change… | the pure core (`periwave_ros/core/…`) | nodes and CLIs (`periwave_ros/…`) |
|---|---|---|
"""

# (what, the core room, the node room): one row of the code map each
CODE_MAP_ROWS = [
    ('the gait (Eq. 1–2), its slews and ramps, cords (Eq. 3), joint ↔ cord ↔ motor, '
     'what is feasible',
     '`gait/`: `gait.py`, `cables.py` (`cord_model`), `kinematics.py`, `feasibility.py`, '
     '`config.py` (the gait, kinematics and geometry parameters)',
     '`gait/`: `gait_generator.py`, `cable_kinematics.py`'),
    ("the bridge's safety rules (states, goal checks, slew), its diagnostics and timing",
     '`bridge/`: `bridge_core.py`, `goals.py`, `motors.py`, `calibration.py`, '
     '`bridge_params.py`, `bridge_diagnostics.py`, `slow_poll.py`, `cycle_stats.py`, '
     '`realtime.py`; `bridge_logic.py` names them all',
     '`bridge/`: `dynamixel_bridge.py` (lifecycle, control thread), `thread_intake.py` '
     '(its goal intake)'),
    ('serial I/O with the servos: Protocol 2.0, the control table, the virtual 2XL430 bus, '
     'commissioning',
     '`bus/`: `dxl_bus.py` (one `DxlError`), `control_table.py`, `vbus_framing.py` '
     '(packets), `vbus_axis.py` (one axis), `virtual_bus.py` (pty, units, faults), '
     '`commissioning.py`',
     '`bus/`: `virtual_servos.py`, `servo_setup.py`'),
    ('bags: format, recording, playback',
     '`bag/`: writer, reader, repair, metadata, qos, export; `recording.py`, '
     "`topic_selection.py`, `clocks.py` (the recorder's and the player's helpers)",
     '`bag/`: `bag_recorder.py`, `bag_player.py`, `bag_tool.py`'),
    ('trials: protocols, running them, their numbers',
     '`trials/`: `protocol.py`, `mocap.py`, `tracking.py`, `quality.py` (what counts as a '
     'measurement), `analysis.py`, `stats.py`',
     '`trials/`: `trial_runner.py`, `analyze.py`; the protocols in `params/protocols/`'),
    ('the MuJoCo twin',
     '`twin/`: model, sim, plant, servo, offline, sweep, shape, render, node_config',
     '`twin/`: `twin.py`, `twin_sweep.py`'),
    ('a parameter: its description, bounds and default',
     "each room's table (`gait/config.py`, `bridge/bridge_params.py`, `bag/recording.py`, "
     '`twin/node_config.py`); the machinery `parameters/params.py`; the README and '
     '`params/` tables `parameters/param_docs.py` → `scripts/regenerate_docs.py`',
     '`ros/ros_params.py`'),
    ('the live view', '',
     '`view/`: `robot_markers.py`, `foxglove_live.py` (`bringup --foxglove`)'),
    ('the whole stack in one command, `ros2 launch`', '',
     '`stack/`: `bringup.py`, `launch_plan.py` (what `launch/periwave.launch.py` starts), '
     '`launch_shield.py` (its bus)'),
    ('what every node shares', '',
     "`ros/`: `ros_main.py` (every executable's start and signals), `ros_params.py`, "
     '`ros_graph.py` (the two-stacks checks), `qos.py`, `rclpy_take.py` (the one module '
     "below rclpy's public API)"),
    ('what the package installs', '',
     '`setup.py`, `requirements.txt`, `package.xml` (`test/test_packaging.py`)'),
]

CODE_MAP = CODE_MAP_HEAD + ''.join(f'| {what} | {core or "—"} | {nodes or "—"} |\n'
                                   for what, core, nodes in CODE_MAP_ROWS)


class Report:
    """What the run did and what it could not do, printed at the end."""

    def __init__(self):
        self.sections = collections.OrderedDict()

    def add(self, section: str, line: str) -> None:
        self.sections.setdefault(section, []).append(line)

    def show(self) -> None:
        for section, lines in self.sections.items():
            print(f'\n== {section} ({len(lines)})')
            for line in lines:
                print(f'  {line}')


# -- the plan -------------------------------------------------------------------------------

def module_of(path: str) -> str:
    """Return the dotted module of a repository path (a package's __init__ gives the package)."""
    parts = path[:-len('.py')].split('/')
    if parts[-1] == '__init__':
        parts = parts[:-1]
    return '.'.join(parts)


def plan(root: str, report: Report) -> Tuple[List[Tuple[str, str]], Dict[str, str],
                                             Dict[str, str], List[str]]:
    """Return (moves, dotted renames, path renames, room dirs) for the tree as it is now."""
    moves, renames, paths, rooms = [], {}, {}, []
    for base, table in (('periwave_ros/core', CORE_ROOMS), ('periwave_ros', NODE_ROOMS)):
        mapped = set()
        for room, (_doc, modules) in table.items():
            room_dir = f'{base}/{room}'
            rooms.append(room_dir)
            if os.path.isfile(os.path.join(root, room_dir + '.py')) and room not in modules:
                sys.exit(f'rooms.py: {room_dir}.py exists and is not mapped into {room_dir}/: '
                         'a package and a module of one name; rename one, then re-run')
            for name in modules:
                mapped.add(name)
                old, new = f'{base}/{name}.py', f'{room_dir}/{name}.py'
                old_exists = os.path.isfile(os.path.join(root, old))
                new_exists = os.path.isfile(os.path.join(root, new))
                if old_exists and new_exists:
                    report.add('CONFLICT: both paths exist, not moved', f'{old} and {new}')
                    continue
                if old_exists:
                    moves.append((old, new))
                elif new_exists:
                    report.add('already in its room', new)
                else:
                    report.add('IN THE MAPPING BUT MISSING (removed or renamed?)', old)
                    continue
                old_mod, new_mod = module_of(old), module_of(new)
                # a stale reference to an old path can be fixed unless that path is taken now
                taken = os.path.isdir(os.path.join(root, base, name)) and not old_exists
                if not taken:
                    renames[old_mod] = new_mod
                    paths[old] = new
                    short = old[len('periwave_ros/'):]
                    if short.startswith('core/'):
                        paths[short] = new[len('periwave_ros/'):]
        for entry in sorted(os.listdir(os.path.join(root, base))):
            full = os.path.join(root, base, entry)
            if entry.endswith('.py') and entry != '__init__.py' and entry[:-3] not in mapped:
                report.add('NEW MODULE NOT IN THE MAPPING: LEFT IN PLACE', f'{base}/{entry}')
            elif (os.path.isdir(full) and os.path.isfile(os.path.join(full, '__init__.py'))
                  and entry not in table and entry not in ('core', 'twin')):
                report.add('sub-package not in the mapping, left as it is', f'{base}/{entry}/')
    return moves, renames, paths, rooms


def apply_moves(root: str, moves, rooms, dry_run: bool, report: Report) -> None:
    """Create the rooms' __init__.py files and git mv every module of the plan."""
    docs = {f'periwave_ros/core/{r}': d for r, (d, _m) in CORE_ROOMS.items()}
    docs.update({f'periwave_ros/{r}': d for r, (d, _m) in NODE_ROOMS.items()})
    for room_dir in rooms:
        init = os.path.join(room_dir, '__init__.py')
        if os.path.exists(os.path.join(root, init)):
            continue
        report.add('created', init)
        if not dry_run:
            os.makedirs(os.path.join(root, room_dir), exist_ok=True)
            with open(os.path.join(root, init), 'w', encoding='utf-8') as handle:
                handle.write(f'"""{docs[room_dir]}"""\n')
            subprocess.run(['git', 'add', init], cwd=root, check=True)
    for old, new in moves:
        report.add('moved', f'{old} -> {new}')
        if not dry_run:
            subprocess.run(['git', 'mv', old, new], cwd=root, check=True)


# -- rewriting text -------------------------------------------------------------------------

class Renamer:
    """Dotted names, short ``core.<m>`` forms and paths, old to new."""

    DOTTED = re.compile(r'(?<![\w.])periwave_ros(?:\.\w+)+')
    SHORT = re.compile(r'(?<![\w.])core(?:\.\w+)+')
    PATH = re.compile(r'(?<![\w/.-])(?:periwave_ros/)?(?:core/)?\w+\.py(?!\w)')

    def __init__(self, renames: Dict[str, str], paths: Dict[str, str]):
        self.renames = renames
        self.paths = paths
        self.short = {k[len('periwave_ros.'):]: v[len('periwave_ros.'):]
                      for k, v in renames.items() if k.startswith('periwave_ros.core.')}

    @staticmethod
    def _prefix(name: str, table: Dict[str, str]) -> str:
        parts = name.split('.')
        for end in range(len(parts), 0, -1):
            head = '.'.join(parts[:end])
            if head in table:
                return '.'.join([table[head]] + parts[end:])
        return name

    def dotted(self, name: str) -> str:
        return self._prefix(name, self.renames)

    def text(self, text: str, prose: bool) -> str:
        """Rewrite a piece of text; prose (a string, a comment, Markdown) also gets short forms."""
        text = self.DOTTED.sub(lambda m: self.dotted(m.group(0)), text)
        if prose:
            text = self.SHORT.sub(lambda m: self._prefix(m.group(0), self.short), text)
            text = self.PATH.sub(lambda m: self.paths.get(m.group(0), m.group(0)), text)
        return text


def google_name_key(name: str):
    return (name.lower(), name)


def format_from(indent: str, level: int, module: str, aliases, comment: str,
                vertical: bool = False) -> List[str]:
    """
    Return the lines of one ``from`` statement, parenthesised if one line is too long.

    Parenthesised, the names are packed four columns in (the package's usual form), or one a
    line with a trailing comma if ``vertical`` (the original statement's form).
    """
    aliases = sorted(aliases, key=lambda a: google_name_key(a[0]))
    names = [a[0] if not a[1] else f'{a[0]} as {a[1]}' for a in aliases]
    head = f'{indent}from {"." * level}{module} import '
    tail = f'  {comment}' if comment else ''
    line = head + ', '.join(names) + tail
    if len(line) <= MAX_COLUMNS:
        return [line]
    inner = indent + '    '
    if vertical:
        return [head + '(' + tail] + [f'{inner}{n},' for n in names] + [f'{indent})']
    lines, current = [head + '(' + tail], inner
    for number, name in enumerate(names):
        piece = name + (')' if number == len(names) - 1 else ',')
        if current != inner and len(current) + 1 + len(piece) > MAX_COLUMNS:
            lines.append(current)
            current = inner
        current += (' ' if current != inner else '') + piece
    return lines + [current]


class PythonFile:
    """One Python source file and its rewrite."""

    def __init__(self, path: str, old_module: str, new_module: str, is_package: bool,
                 source: str, renamer: Renamer, report: Report):
        self.path = path
        self.old_module = old_module
        self.new_module = new_module
        self.is_package = is_package
        self.source = source
        self.renamer = renamer
        self.report = report

    def _package(self, module: str) -> List[str]:
        parts = module.split('.')
        return parts if self.is_package else parts[:-1]

    def _groups(self, module: str, aliases) -> 'collections.OrderedDict[str, list]':
        """Group a from-import's names by the (new, absolute) module they now come from."""
        groups = collections.OrderedDict()
        base = self.renamer.dotted(module)
        for name, asname in aliases:
            full = f'{module}.{name}'
            if name != '*' and full in self.renamer.renames:
                parent, new_name = self.renamer.renames[full].rsplit('.', 1)
                groups.setdefault(parent, []).append((new_name, asname))
            else:
                groups.setdefault(base, []).append((name, asname))
        return groups

    def _relative(self, target: str) -> Tuple[int, str]:
        package = self._package(self.new_module)
        parts = target.split('.')
        common = 0
        while common < min(len(package), len(parts)) and package[common] == parts[common]:
            common += 1
        return len(package) - common + 1, '.'.join(parts[common:])

    def _statement(self, node, indent: str, comment: str,
                   vertical: bool = False) -> Optional[List[str]]:
        """Return the new lines of an import statement, or None if it is unchanged."""
        if isinstance(node, ast.Import):
            changed = False
            names = []
            for alias in node.names:
                new = self.renamer.dotted(alias.name)
                changed |= new != alias.name
                names.append(new + (f' as {alias.asname}' if alias.asname else ''))
            if not changed:
                return None
            tail = f'  {comment}' if comment else ''
            return [f'{indent}import {", ".join(names)}{tail}']
        aliases = [(a.name, a.asname) for a in node.names]
        if node.level == 0:
            module = node.module
            if not module.startswith(PACKAGE):
                return None
            groups = self._groups(module, aliases)
            if list(groups) == [module]:
                return None
            lines = []
            for target in sorted(groups, key=google_name_key):
                lines += format_from(indent, 0, target, groups[target], comment, vertical)
            return lines
        package = self._package(self.old_module)
        base = package[:len(package) - (node.level - 1)]
        module = '.'.join(base + ([node.module] if node.module else []))
        groups = self._groups(module, aliases)
        statements = []
        for target, names in groups.items():
            statements.append(self._relative(target) + (names,))
        if len(statements) == 1 and statements[0][:2] == (node.level, node.module or ''):
            return None
        lines = []
        for level, rel, names in sorted(statements, key=lambda s: (s[0], google_name_key(s[1]))):
            lines += format_from(indent, level, rel, names, comment, vertical)
        return lines

    def rewrite(self) -> Tuple[str, set]:
        """Return the new source and the (new) line numbers this rewrite touched."""
        try:
            tree = ast.parse(self.source)
        except SyntaxError as error:
            self.report.add('NOT PARSED (text rewrite only)', f'{self.path}: {error}')
            return self.renamer.text(self.source, prose=True), set()
        lines = self.source.splitlines(keepends=True)
        prose = self._prose_spans(lines)
        replaced = {}  # first line (0-based) -> (last line, new lines)
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            first, last = node.lineno - 1, node.end_lineno - 1
            before = lines[first][:node.col_offset]
            after = lines[last][node.end_col_offset:].strip()
            comments = [c for r, c in prose.get('comments', []) if first <= r <= last]
            indent = before
            if before.strip() or (after and not after.startswith('#')):
                new = self._statement(node, '', '')
                if new is not None:
                    self.report.add('COULD NOT REWRITE (shares a line)',
                                    f'{self.path}:{node.lineno}')
                continue
            vertical = last > first and lines[last].split('#')[0].strip() == ')'
            new = self._statement(node, indent, '  '.join(comments), vertical)
            if new is not None:
                replaced[first] = (last, new)
        out, touched, row = [], set(), 0
        while row < len(lines):
            if row in replaced:
                last, new = replaced[row]
                for text in new:
                    touched.add(len(out))
                    out.append(text + '\n')
                row = last + 1
                continue
            line = lines[row]
            new = self._rewrite_line(row, line, prose)
            if new != line:
                touched.add(len(out))
            out.append(new)
            row += 1
        return ''.join(out), touched

    def _prose_spans(self, lines: List[str]) -> dict:
        """Return {'spans': {row: [(start, end)]}, 'comments': [(row, text)]} of strings."""
        spans = collections.defaultdict(list)
        comments = []
        string_types = {tokenize.STRING}
        for name in ('FSTRING_MIDDLE',):
            if hasattr(tokenize, name):
                string_types.add(getattr(tokenize, name))
        try:
            tokens = list(tokenize.generate_tokens(io.StringIO(''.join(lines)).readline))
        except (tokenize.TokenError, SyntaxError):
            return {'spans': spans, 'comments': comments}
        for token in tokens:
            if token.type == tokenize.COMMENT:
                comments.append((token.start[0] - 1, token.string))
            if token.type in string_types or token.type == tokenize.COMMENT:
                (r0, c0), (r1, c1) = token.start, token.end
                for r in range(r0 - 1, r1):
                    start = c0 if r == r0 - 1 else 0
                    end = c1 if r == r1 - 1 else len(lines[r])
                    spans[r].append((start, end))
        return {'spans': spans, 'comments': comments}

    def _rewrite_line(self, row: int, line: str, prose: dict) -> str:
        pieces, pos = [], 0
        for start, end in sorted(prose['spans'].get(row, [])):
            pieces.append(self.renamer.text(line[pos:start], prose=False))
            pieces.append(self.renamer.text(line[start:end], prose=True))
            pos = end
        pieces.append(self.renamer.text(line[pos:], prose=False))
        return ''.join(pieces)


# -- import order and line length -----------------------------------------------------------

def google_import_key(node):
    if isinstance(node, ast.Import):
        return (0, [google_name_key(a.name) for a in node.names], [])
    return (node.level, [google_name_key(node.module or '')],
            [google_name_key(a.name) for a in node.names])


def sort_import_blocks(source: str, touched: set) -> Tuple[str, set]:
    """Re-sort each module-level run of imports that holds a touched line (Google order)."""
    tree = ast.parse(source)
    lines = source.splitlines(keepends=True)
    blocks, current = [], []
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            if current and not _adjacent(lines, current[-1], node):
                blocks.append(current)
                current = []
            current.append(node)
        else:
            if current:
                blocks.append(current)
            current = []
    if current:
        blocks.append(current)
    edits = []
    for block in blocks:
        rows = set(range(block[0].lineno - 1, block[-1].end_lineno))
        if len(block) < 2 or not rows & touched:
            continue
        chunks, start = [], block[0].lineno - 1
        for node in block:
            chunk = lines[start:node.end_lineno]
            chunks.append((google_import_key(node), chunk))
            start = node.end_lineno
        ordered = sorted(chunks, key=lambda c: c[0])
        if ordered != chunks:
            edits.append((block[0].lineno - 1, block[-1].end_lineno,
                          [line for _k, chunk in ordered for line in chunk]))
    for first, end, new in reversed(edits):
        lines[first:end] = new
        touched |= set(range(first, end))
    return ''.join(lines), touched


def _adjacent(lines: List[str], previous, node) -> bool:
    """Whether only comment lines stand between two imports (no blank line, no code)."""
    between = lines[previous.end_lineno:node.lineno - 1]
    return all(line.strip().startswith('#') for line in between)


LIST_ITEM = re.compile(r'^\s*(?:[*-] |\d+\. |\.\. |:\w[\w ]*:(?:\s|$)|>>>)')


def wrap_long_lines(path: str, source: str, touched: set, report: Report) -> str:
    """Wrap the touched lines longer than 99 columns; report those it cannot wrap."""
    for _attempt in range(20):
        lines = source.splitlines(keepends=True)
        long_rows = [r for r in sorted(touched)
                     if r < len(lines) and len(lines[r].rstrip('\n')) > MAX_COLUMNS]
        if not long_rows:
            return source
        row = long_rows[0]
        new = _wrap(lines, row)
        if new is None:
            report.add('LINE STILL OVER 99 COLUMNS (wrap it by hand)',
                       f'{path}:{row + 1}: {lines[row].strip()[:80]}')
            touched.discard(row)
            continue
        lines[row:row + new[0]] = new[1]
        added = len(new[1]) - new[0]
        touched = {r if r <= row else r + added for r in touched}
        touched |= set(range(row, row + len(new[1])))
        source = ''.join(lines)
    return source


def _tokens(lines: List[str]) -> list:
    try:
        return list(tokenize.generate_tokens(io.StringIO(''.join(lines)).readline))
    except (tokenize.TokenError, SyntaxError):
        return []


def _docstring_rows(lines: List[str]) -> set:
    """Return the rows (0-based) of every docstring of the module, its classes and functions."""
    rows = set()
    try:
        tree = ast.parse(''.join(lines))
    except SyntaxError:
        return rows
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                rows |= set(range(body[0].lineno - 1, body[0].end_lineno))
    return rows


def _wrap(lines: List[str], row: int):
    """Return (lines replaced, new lines) for a long line, or None."""
    line = lines[row].rstrip('\n')
    stripped = line.lstrip()
    indent = line[:len(line) - len(stripped)]
    if stripped.startswith('#'):
        return _reflow(lines, row, indent + '# ', lambda s: s.lstrip().startswith('# ')
                       and not LIST_ITEM.match(s.lstrip()[2:]))
    docstrings = _docstring_rows(lines)
    if row in docstrings:
        if (row - 1 not in docstrings or stripped.endswith(('"""', "'''"))
                or LIST_ITEM.match(stripped)):
            return None  # a summary line, a closing line or a list item: by hand
        return _reflow(lines, row, indent, lambda s: s.startswith(indent) and s.strip()
                       and not s[len(indent):].startswith(' ') and not LIST_ITEM.match(s)
                       and not s.strip().endswith(('"""', "'''")))
    return _split_code(lines, row, _tokens(lines))


def _reflow(lines, row, prefix, continues):
    """Move the words past 99 columns to the next line of the paragraph (or a new line)."""
    line = lines[row].rstrip('\n')
    cut = line.rfind(' ', len(prefix) + 1, MAX_COLUMNS + 1)
    if cut <= len(prefix):
        return None
    head, rest = line[:cut].rstrip(), line[cut + 1:].strip()
    following = lines[row + 1].rstrip('\n') if row + 1 < len(lines) else ''
    if following and continues(following):
        body = following[len(prefix):].strip() if following.startswith(prefix) else None
        if body is not None:
            return 2, [head + '\n', prefix + rest + ' ' + body + '\n']
    return 1, [head + '\n', prefix + rest + '\n']


def _split_code(lines, row, tokens):
    """Split a code line: after a comma, inside a string, or its trailing comment moved up."""
    line = lines[row].rstrip('\n')
    stack, commas, long_string, comment = [], [], None, None
    for token in tokens:
        if token.start[0] - 1 > row:
            break
        on_row = token.start[0] - 1 == row
        if token.type == tokenize.OP and token.string in '([{':
            stack.append(token)
        elif token.type == tokenize.OP and token.string in ')]}':
            if stack:
                stack.pop()
        elif (token.type == tokenize.OP and token.string == ',' and on_row
              and token.end[1] <= MAX_COLUMNS and stack):
            commas.append((token.end[1], stack[-1]))
        elif (token.type == tokenize.STRING and on_row and token.end[0] == token.start[0]
              and token.start[1] < MAX_COLUMNS - 4 < token.end[1] and stack):
            long_string = (token, stack[-1])
        elif token.type == tokenize.COMMENT and on_row:
            comment = token
    first = line[:len(line) - len(line.lstrip())]
    if comment is not None and len(line[:comment.start[1]].rstrip()) <= MAX_COLUMNS:
        code_starts_row = not stack or stack[0].start[0] - 1 == row
        if code_starts_row:  # the comment goes above the statement, as a comment line
            return 1, [first + comment.string + '\n', line[:comment.start[1]].rstrip() + '\n']
    splits = []  # the continuation nearest the left margin, then the longest first part
    for cut, opener in commas:
        rest = line[cut:].strip()
        indent = _continuation_indent(line, row, opener, first)
        if rest and not rest.startswith('#') and indent is not None:
            splits.append((len(indent), -cut, indent, rest))
    if splits:
        _width, cut, indent, rest = min(splits)
        return _join_next(lines, row, line[:-cut].rstrip(), indent, rest)
    if long_string is not None:
        token, opener = long_string
        text = token.string
        quote = text[-1]
        prefix_len = len(text) - len(text.lstrip('rRbBfFuU'))
        body_start = token.start[1] + prefix_len + 1
        cut = line.rfind(' ', body_start, MAX_COLUMNS - 1)
        indent = _continuation_indent(line, row, opener, first)
        indent = ' ' * token.start[1]  # under the string: a visual indent pycodestyle takes
        piece = line[body_start:cut]
        in_braces = 'f' in text[:prefix_len].lower() and piece.count('{') != piece.count('}')
        if cut > body_start and indent is not None and '\\' not in text and not in_braces:
            head = line[:cut + 1] + quote
            rest = (text[:prefix_len] + quote + line[cut + 1:]).strip()
            following = lines[row + 1].rstrip('\n') if row + 1 < len(lines) else ''
            plain = prefix_len == 0 and rest.endswith(quote)
            if (plain and following.startswith(indent + quote)
                    and not following[len(indent):].startswith(quote * 3)):
                # the string goes on in the next line: the cut words join its literal
                return 2, [head + '\n', indent + rest[:-1] + following[len(indent) + 1:] + '\n']
            return 1, [head + '\n', indent + rest + '\n']
    return None


def _join_next(lines, row, head, indent, rest):
    """Put ``rest`` on the next line if that line goes on at the same indent and it fits."""
    following = lines[row + 1].rstrip('\n') if row + 1 < len(lines) else ''
    body = following[len(indent):]
    joined = f'{indent}{rest} {body}'
    if (following.startswith(indent) and body and not body[0].isspace()
            and not body.startswith(('#', ')', ']', '}')) and not rest.rstrip().endswith('#')
            and len(joined) <= MAX_COLUMNS):
        return 2, [head + '\n', joined + '\n']
    return 1, [head + '\n', indent + rest + '\n']


def _continuation_indent(line, row, opener, first):
    """Return the indent of a continuation line inside the bracket ``opener``, or None."""
    if opener.start[0] - 1 == row:
        if not line[opener.end[1]:].strip():
            return None
        return ' ' * opener.end[1]
    return first


# -- the run --------------------------------------------------------------------------------

def tracked_files(root: str) -> List[str]:
    listed = subprocess.run(['git', 'ls-files', '--'] + TARGETS, cwd=root, check=True,
                            capture_output=True, text=True).stdout.split()
    return sorted(p for p in listed if p != SELF and os.path.isfile(os.path.join(root, p)))


def fix_file_depth(path: str, source: str, report: Report) -> str:
    """Add one to Path(__file__).parents[N] of a module moved one package deeper."""
    def deeper(match):
        report.add('parents[N] of a moved module, N + 1 (check it)',
                   f'{path}: {match.group(0)}')
        return f'{match.group(1)}{int(match.group(2)) + 1}{match.group(3)}'
    source = re.sub(r'(\.parents\[)(\d+)(\])', deeper, source)
    source = re.sub(r'(len\(\w+\.parents\) > )(\d+)()', deeper, source)
    for number, line in enumerate(source.splitlines(), 1):
        if '__file__' in line and 'parents[' not in line:
            report.add('__file__ IN A MOVED MODULE (check the path by hand)',
                       f'{path}:{number}: {line.strip()}')
    return source


def apply_fixups(path: str, source: str, node_rooms: Dict[str, str], report: Report) -> str:
    """Turn ``f'periwave_ros.{name}'`` into ``NODE_MODULES[name]``, the table added here."""
    if not NODE_FSTRING.search(source) or not node_rooms:
        return source
    source = NODE_FSTRING.sub(lambda m: f'NODE_MODULES[{m.group(1)}]', source)
    report.add('dynamic module names now NODE_MODULES[name] (a table added after the imports)',
               path)
    try:
        tree = ast.parse(source)
    except SyntaxError:
        report.add('SYNTAX ERROR AFTER THE REWRITE (a bug of this script)', path)
        return source
    imports = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    if not imports or 'NODE_MODULES = {' in source:
        return source
    lines = source.splitlines(keepends=True)
    at = imports[-1].end_lineno
    comment = '# the module of each executable for python -m, by its name (scripts/rooms.py)'
    table = ['\n', comment + '\n', 'NODE_MODULES = {\n']
    table += [f"    '{name}': 'periwave_ros.{room}.{name}',\n"
              for name, room in sorted(node_rooms.items())]
    table.append('}\n')
    return ''.join(lines[:at] + table + lines[at:])


def rewrite_all(root: str, moves, renames, paths, dry_run: bool, report: Report) -> None:
    renamer = Renamer(renames, paths)
    new_to_old = {new: old for old, new in moves}
    node_rooms = {name: room for room, (_d, names) in NODE_ROOMS.items() for name in names
                  if module_of(f'periwave_ros/{name}.py') in renames}
    files = tracked_files(root)
    if dry_run:  # the files are still at their old paths
        old_to_new = dict(moves)
        files = [old_to_new.get(p, p) for p in files]
    for path in files:
        old_path = new_to_old.get(path, path)
        read = os.path.join(root, old_path if dry_run else path)
        try:
            with open(read, encoding='utf-8') as handle:
                source = handle.read()
        except UnicodeDecodeError:
            continue
        if path.endswith('.py'):
            new_source = rewrite_python(path, old_path, source, renamer, report)
            if path in new_to_old:
                new_source = fix_file_depth(path, new_source, report)
            new_source = apply_fixups(path, new_source, node_rooms, report)
        elif path.endswith(TEXT_SUFFIXES):
            new_source = renamer.text(source, prose=True)
        else:
            continue
        for number, line in enumerate(new_source.splitlines(), 1):
            if DYNAMIC.search(line):
                report.add('DYNAMIC MODULE NAME (check by hand)',
                           f'{path}:{number}: {line.strip()}')
        if new_source != source:
            report.add('rewritten', path)
            if not dry_run:
                with open(os.path.join(root, path), 'w', encoding='utf-8') as handle:
                    handle.write(new_source)


def rewrite_python(path, old_path, source, renamer, report) -> str:
    is_package = path.endswith('__init__.py')
    part = PythonFile(path, module_of(old_path), module_of(path), is_package, source,
                      renamer, report)
    new_source, touched = part.rewrite()
    if new_source == source:
        return source
    try:
        new_source, touched = sort_import_blocks(new_source, touched)
    except SyntaxError as error:
        report.add('SYNTAX ERROR AFTER THE REWRITE (a bug of this script)', f'{path}: {error}')
        return new_source
    for fix_path, old, new in TEXT_FIXUPS:
        if path == fix_path and old in new_source:
            new_source = new_source.replace(old, new)
            report.add('shortened a line by hand-written rule', f'{path}: {new}')
    return wrap_long_lines(path, new_source, touched, report)


def replace_code_map(root: str, report: Report) -> None:
    path = os.path.join(root, 'README.md')
    with open(path, encoding='utf-8') as handle:
        text = handle.read()
    match = re.search(r'^## Code map\n.*?(?=^## )', text, re.MULTILINE | re.DOTALL)
    if not match:
        report.add('README has no "## Code map" section: paste CODE_MAP by hand', 'README.md')
        return
    with open(path, 'w', encoding='utf-8') as handle:
        handle.write(text[:match.start()] + CODE_MAP + '\n' + text[match.end():])
    report.add('rewritten', 'README.md (the code map replaced)')


def regenerate_docs(root: str, report: Report) -> None:
    env = dict(os.environ, PYTHONPATH=root)
    done = subprocess.run([sys.executable, os.path.join('scripts', 'regenerate_docs.py')],
                          cwd=root, env=env, capture_output=True, text=True)
    if done.returncode:
        report.add('REGENERATE_DOCS FAILED', done.stderr.strip().splitlines()[-1])
    else:
        report.add('regenerated', 'README parameter tables and params/*.yaml')


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--dry-run', action='store_true',
                        help='print the plan and what would be rewritten; change nothing')
    parser.add_argument('--readme-code-map', action='store_true',
                        help="replace README's '## Code map' section with CODE_MAP")
    parser.add_argument('--print-code-map', action='store_true',
                        help='print the code map of the new layout and exit')
    parser.add_argument('--no-regenerate', action='store_true',
                        help='do not run scripts/regenerate_docs.py at the end')
    args = parser.parse_args(argv)
    if args.print_code_map:
        print(CODE_MAP)
        return 0
    root = os.getcwd()
    if not os.path.isfile(os.path.join(root, 'periwave_ros', 'core', '__init__.py')):
        sys.exit('rooms.py: run it from the repository root (no periwave_ros/core/ here)')
    report = Report()
    moves, renames, paths, rooms = plan(root, report)
    apply_moves(root, moves, rooms, args.dry_run, report)
    rewrite_all(root, moves, renames, paths, args.dry_run, report)
    if not args.dry_run:
        if args.readme_code_map:
            replace_code_map(root, report)
        if not args.no_regenerate:
            regenerate_docs(root, report)
    report.show()
    loud = [s for s in report.sections if s.isupper() or s.split(':')[0].isupper()]
    if loud:
        print('\nrooms.py: see the sections in capitals above', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
