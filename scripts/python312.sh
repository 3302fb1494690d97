#!/usr/bin/env bash
# Print the path of a Python >= 3.12 interpreter (LeRobot 0.6.1 needs it): PATH first, then pyenv's versions.
ok() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; }
for c in python3.12 python3.13 python3; do
  p=$(command -v "$c" 2>/dev/null) && ok "$p" && { echo "$p"; exit 0; }
done
root=$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")
for p in "$root"/versions/3.12*/bin/python3 "$root"/versions/3.13*/bin/python3; do
  [ -x "$p" ] && ok "$p" && { echo "$p"; exit 0; }
done
echo "no Python >= 3.12 found (install one, e.g. 'pyenv install 3.12')" >&2
exit 1
