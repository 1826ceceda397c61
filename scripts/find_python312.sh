#!/usr/bin/env bash
# Print the path of a working Python 3.12 interpreter: python3.12 on PATH, else pyenv's, else uv's.
set -u
works() { [ -n "$1" ] && "$1" -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1; }
for candidate in "$(command -v python3.12 2>/dev/null)" \
                 $(ls -d "$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")"/versions/3.12*/bin/python3.12 2>/dev/null) \
                 "$(uv python find 3.12 2>/dev/null)"; do
  if works "$candidate"; then echo "$candidate"; exit 0; fi
done
echo "error: no Python 3.12 found. lerobot 0.6.1 needs Python >= 3.12: install it (e.g. 'pyenv install 3.12' or 'uv python install 3.12') and retry." >&2
exit 1
