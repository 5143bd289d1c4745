"""
Benchmark the protocol loader on hostile files: how long each refusal takes, and its memory.

The files are the ones of test_protocol.py (issue 20): ``9**9**9``, a billion laughs of
aliases, latin-1 text, a 5000-deep list, 200 000 minus signs, a 629 x 601 grid, a key in both
``fixed`` and ``grid``, a 5000-digit integer, a 300 KB file; and, for scale, the shipped
phase_sweep (8 settings) loaded whole. Each is loaded ``--repeats`` times in this process
(:func:`periwave_ros.core.protocol.load`); the median and the maximum are printed, with the
peak resident memory of the process at the end.

Run: ``PYTHONPATH=. python benchmarks/bench_protocol.py`` (a few seconds).
"""

import argparse
import os
from pathlib import Path
import resource
import statistics
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, '..', 'test'))


def main() -> int:
    """Print the time of every refusal (median and max of the repeats)."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--repeats', type=int, default=7)
    args = parser.parse_args()
    from periwave_ros.core import protocol as proto
    from test_protocol import HOSTILE, SHIPPED
    print(f'{"file":<16} {"median ms":>10} {"max ms":>8}  outcome')
    with tempfile.TemporaryDirectory() as folder:
        cases = []
        for name, content, _ in HOSTILE:
            path = Path(folder) / name
            path.write_bytes(content if isinstance(content, bytes) else content.encode())
            cases.append((name, path))
        cases.append(('phase_sweep', Path(SHIPPED) / 'phase_sweep.yaml'))
        for name, path in cases:
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                try:
                    proto.load(path)
                    outcome = 'loaded'
                except proto.ProtocolError as error:
                    outcome = str(error).split(': ', 1)[1][:60]
                times.append((time.perf_counter() - start) * 1e3)
            print(f'{name:<16} {statistics.median(times):>10.2f} {max(times):>8.2f}  {outcome}')
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f'peak resident memory of this process: {peak_mb:.0f} MB')
    return 0


if __name__ == '__main__':
    sys.exit(main())
