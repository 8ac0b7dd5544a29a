"""Prints one of the README's two Quickstart commands: `demo` (the first) or `test` (the second)."""

import re
import sys
from pathlib import Path

text = (Path(__file__).resolve().parent.parent / "README.md").read_text()
section = text.split("## Quickstart", 1)[1]
block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
commands = [line for line in block.splitlines() if line.strip() and not line.startswith("#")]
if len(commands) != 2:
    sys.exit(f"README Quickstart must hold exactly two commands, found {len(commands)}")
print(commands[{"demo": 0, "test": 1}[sys.argv[1]]])
