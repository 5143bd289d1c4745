"""
Regenerate what is generated from the parameter specs: docs/parameters.md and params/*.yaml.

The one generator of those files (the rendering is :mod:`periwave_ros.core.param_docs`).
Usage: python scripts/regenerate_docs.py   (from the repository root; test/test_docs.py
fails until the committed files match)
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from periwave_ros.core import param_docs  # noqa: E402

BEGIN, END = '<!-- params:begin -->\n', '<!-- params:end -->'


def main() -> None:
    """Rewrite the parameter block of docs/parameters.md and every params/<node>.yaml."""
    with open(os.path.join('docs', 'parameters.md'), encoding='utf-8') as handle:
        readme = handle.read()
    start = readme.index(BEGIN) + len(BEGIN)
    readme = readme[:start] + param_docs.readme_tables() + readme[readme.index(END):]
    with open(os.path.join('docs', 'parameters.md'), 'w', encoding='utf-8') as handle:
        handle.write(readme)
    for node in param_docs.TABLES:
        with open(os.path.join('params', f'{node}.yaml'), 'w', encoding='utf-8') as handle:
            handle.write(param_docs.params_yaml(node))
        print(f'wrote params/{node}.yaml')
    with open(os.path.join('params', 'robot_geometry.yaml'), 'w', encoding='utf-8') as handle:
        handle.write(param_docs.geometry_yaml())
    print('wrote params/robot_geometry.yaml')


if __name__ == '__main__':
    main()
