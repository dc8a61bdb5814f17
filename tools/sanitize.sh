#!/usr/bin/env bash
# The compiled kernels (tmaze/models/_csr.c, tmaze/sim/_rays.c) under AddressSanitizer and
# UndefinedBehaviorSanitizer: both are built, with gcc, in a temporary copy of the tracked
# files (never in this checkout, whose own builds stay as they are), and the tests that drive
# them run from that copy. Any out-of-bounds access, use after free or undefined behaviour in
# a kernel aborts the run with the sanitizer's report.
#
#   tools/sanitize.sh [pytest arguments]        (make test-sanitize ARGS=...)
#
# PY names the Python to use (default: .venv/bin/python of this checkout; it must have the
# test dependencies installed), CC the compiler (default gcc). Nothing is skipped quietly:
# without gcc, the sanitizer runtimes or a working sanitized build this fails with one line.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="${PY:-$root/.venv/bin/python}"
cc="${CC:-gcc}"

die() {
    echo "tools/sanitize.sh: $*" >&2
    exit 1
}

command -v git >/dev/null || die "no git (the copy is made of the tracked files)"
git -C "$root" rev-parse --git-dir >/dev/null 2>&1 || die "$root is not a git checkout"
command -v "$cc" >/dev/null || die "no C compiler '$cc' (install gcc: the sanitizer build needs it)"
found="$(command -v "$py")" || die "no Python at $py (run 'make test' once, or set PY=)"
# absolute, as the tests run from the copy (the folder, not the link: a venv's python is one)
py="$(cd "$(dirname "$found")" && pwd)/$(basename "$found")"
libasan="$("$cc" -print-file-name=libasan.so)"
libubsan="$("$cc" -print-file-name=libubsan.so)"
# gcc prints the bare name back when it has no such library
[[ "$libasan" == /* && -e "$libasan" ]] ||
    die "$cc has no libasan.so (Debian: apt-get install libgcc-12-dev libasan8)"
[[ "$libubsan" == /* && -e "$libubsan" ]] ||
    die "$cc has no libubsan.so (Debian: apt-get install libgcc-12-dev libubsan1)"

work="$(mktemp -d "${TMPDIR:-/tmp}/tmaze-sanitize.XXXXXX")"
trap 'rm -rf "$work"' EXIT
copy="$work/checkout"
mkdir -p "$copy"

# The tracked files as they are in the working tree (edits included, deleted files left out).
git -C "$root" ls-files -z | (
    cd "$root"
    while IFS= read -r -d '' f; do
        if [[ -e "$f" ]]; then printf '%s\0' "$f"; fi
    done
) | tar -C "$root" --null -T - -cf - | tar -C "$copy" -xf -

include="$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
suffix="$("$py" -c 'import sysconfig; print(sysconfig.get_config_var("EXT_SUFFIX"))')"
[[ -e "$include/Python.h" ]] || die "no Python.h in $include (Debian: apt-get install python3-dev)"

sanitize=(-fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer
    -g -O1 -Wall -shared -fPIC)

# Each ext-module of pyproject.toml as "name<TAB>sources<TAB>its own flags" (its -O level
# dropped: the sanitized build is -O1; -ffp-contract=off and the rest are kept).
modules="$(
    cd "$copy"
    "$py" - <<'EOF'
try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    from pip._vendor import tomli as tomllib
with open("pyproject.toml", "rb") as f:
    ext = tomllib.load(f)["tool"]["setuptools"]["ext-modules"]
for m in ext:
    flags = [a for a in m.get("extra-compile-args", []) if not a.startswith("-O")]
    print(m["name"], " ".join(m["sources"]), " ".join(flags), sep="\t")
EOF
)"
[[ -n "$modules" ]] || die "no [[tool.setuptools.ext-modules]] in pyproject.toml"

export OMP_NUM_THREADS=1 MPLBACKEND=Agg
export ASAN_OPTIONS=detect_leaks=0:abort_on_error=1:halt_on_error=1
export UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1
preload="$libasan $libubsan"

expected=()
while IFS=$'\t' read -r name sources flags; do
    out="$copy/${name//.//}$suffix"
    # shellcheck disable=SC2086  # sources and flags are word lists
    (cd "$copy" && "$cc" "${sanitize[@]}" $flags -I"$include" $sources -o "$out") ||
        die "the sanitized build of $name failed"
    expected+=("$name=$out")
    echo "built $name with ${sanitize[*]} $flags"
done <<<"$modules"

# The sanitizers work in this process at all: a planted heap overflow and a planted signed
# overflow in a throwaway extension built the same way must each abort the interpreter.
canary="$work/canary"
mkdir -p "$canary"
cat >"$canary/_canary.c" <<'EOF'
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <limits.h>
#include <stdlib.h>
static PyObject *overread(PyObject *self, PyObject *arg) {
    const Py_ssize_t n = PyLong_AsSsize_t(arg);
    double *a = calloc((size_t)n, sizeof(double));
    volatile double x = a[n]; /* one past the end */
    free(a);
    return PyFloat_FromDouble(x);
}
static PyObject *overflow(PyObject *self, PyObject *arg) {
    volatile int big = INT_MAX;
    return PyLong_FromLong(big + (int)PyLong_AsLong(arg));
}
static PyMethodDef methods[] = {{"overread", overread, METH_O, NULL},
                                {"overflow", overflow, METH_O, NULL},
                                {NULL, NULL, 0, NULL}};
static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_canary", NULL, -1, methods};
PyMODINIT_FUNC PyInit__canary(void) { return PyModule_Create(&module); }
EOF
"$cc" "${sanitize[@]}" -I"$include" "$canary/_canary.c" -o "$canary/_canary$suffix" ||
    die "the sanitized canary extension does not build"
for planted in "overread 4:heap-buffer-overflow" "overflow 1:signed integer overflow"; do
    call="${planted%%:*}" report="${planted#*:}"
    # (in a subshell whose stderr is dropped: it is where bash says "Aborted")
    if (PYTHONPATH="$canary" LD_PRELOAD="$preload" "$py" -c \
        "import _canary; _canary.${call% *}(${call#* })" >"$canary/out" 2>&1
        exit $?) 2>/dev/null; then
        die "a planted ${report} ran to the end: the sanitizers are not active"
    fi
    grep -q "$report" "$canary/out" ||
        die "a planted ${report} failed without the sanitizer's report: $(tail -n 3 "$canary/out")"
    echo "sanitizers active: a planted ${report} aborts the interpreter"
done

# The tests that drive the kernels, from the copy. PYTHONPATH comes before the editable
# install's finder (appended to sys.meta_path), and the check below makes sure of it: the
# sanitized modules in the copy are the ones loaded, before and after the tests.
tests=(
    tests/test_sparse.py   # the CSR kernel: every ISA path, bad buffers, bad index arrays
    tests/test_sim.py      # the ray kernel against the numpy caster, bad buffers
    tests/test_planted.py  # planted products: weights that reach the kernels
    tests/test_fuzz_products.py  # the planted-product fuzz (its workers inherit the build)
    tests/test_batched.py  # the batched engine (both kernels) against reference reservoirpy
    # training and the closed loop with and without the kernels, bit for bit
    tests/test_evaluate.py::test_an_install_without_the_compiled_kernels_gives_the_same_bits
)
cat >"$work/run.py" <<'EOF'
import importlib
import sys

split = sys.argv.index("--")
expected = dict(a.split("=", 1) for a in sys.argv[1:split])


def check(when: str) -> None:
    for name, path in expected.items():
        got = getattr(importlib.import_module(name), "__file__", None)
        if got != path:
            sys.exit(f"tools/sanitize.sh: {when} the tests, {name} is {got}, not {path}")


check("before")
import pytest  # noqa: E402

code = pytest.main(sys.argv[split + 1 :])
check("after")
sys.exit(code)
EOF
# --capture=sys: a sanitizer's report goes to file descriptor 2, which pytest's default
# capture would swallow along with the process it aborts
cd "$copy"
PYTHONPATH="$copy" LD_PRELOAD="$preload" "$py" "$work/run.py" "${expected[@]}" \
    -- -p no:cacheprovider --capture=sys "${tests[@]}" "$@"
