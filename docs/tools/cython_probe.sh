#!/usr/bin/env bash
# Would compiling the project's Python help? The same source compiled by Cython (no change to
# it, no type declarations: annotation_typing off, because the chain is traced on cdv_autodiff
# nodes through functions annotated `float`), against the interpreted tree, per steady step in
# process (docs/tools/steady_breakdown.py --plain). Needs a C compiler; installs Cython into a
# scratch venv. Usage: bash docs/tools/cython_probe.sh [SCRATCH_DIR]
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
work=${1:-$(mktemp -d /tmp/cdvsim_cython.XXXX)}
rm -rf "$work/tree" && git clone -q "$here" "$work/tree"
python3 -m venv "$work/venv"
"$work/venv/bin/pip" install -q cython setuptools
"$work/venv/bin/pip" install -q -e "$work/tree"
cd "$work/tree"
echo "interpreted: $("$work/venv/bin/python" docs/tools/steady_breakdown.py --plain 2>/dev/null)"
# Cython 3.3 rejects one tuple conditional of cdv_chain_core (incompatible tuple types): a list
sed -i 's/for f in ((False, True) if self._switching else (False,)):/for f in ([False, True] if self._switching else [False]):/' \
    fmus/controller/cdv_chain_core.py
for m in controller/cdv_controller_core controller/cdv_chain_core controller/cdv_state_estimator \
         controller/cdv_rrbfnn controller/cdv_controller_slave plant/cdv_plant_model; do
    (cd fmus && "$work/venv/bin/cythonize" -3 -i -q -X annotation_typing=False "$m.py" > /dev/null 2>&1)
done
ls fmus/controller/*.so fmus/plant/*.so > /dev/null
echo "compiled:    $("$work/venv/bin/python" docs/tools/steady_breakdown.py --plain 2>/dev/null)"
