"""Run the add-on's batch command line with the bpy module, from anywhere:

    .venv/bin/python tools/radiosity_cli.py bake sample_blends/cornell_box.blend --output /tmp/cb.blend

Same arguments and exit status as ``blender -c radiosity ...`` (see radiosity_addon/cli.py).
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from radiosity_addon import cli  # noqa: E402

if __name__ == "__main__":
    sys.exit(cli.main(sys.argv[1:]))
