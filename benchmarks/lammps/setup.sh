#!/usr/bin/env bash
# Installs LAMMPS from PyPI (`lammps[mpi]`: the official wheel plus MPICH) into its own virtual
# environment, benchmarks/lammps/.venv. Not part of CI. Usage: bash benchmarks/lammps/setup.sh
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
python3 -m venv "$here/.venv"
"$here/.venv/bin/pip" install --quiet --upgrade pip
"$here/.venv/bin/pip" install --quiet "lammps[mpi]" numpy
# The wheel's liblammps links libmpi.so.12, which the mpich wheel puts in .venv/lib.
LD_LIBRARY_PATH="$here/.venv/lib" "$here/.venv/bin/python" -c \
  "import lammps; l = lammps.lammps(cmdargs=['-log', 'none', '-screen', 'none']); \
   assert l.has_package('GRANULAR'); print('LAMMPS', l.version(), 'with GRANULAR: ready')"
