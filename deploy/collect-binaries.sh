#!/usr/bin/env bash
# Collects what the runtime image needs from a cargo build into one folder:
#   OUT/bin/pmp, OUT/bin/pmp-torch   the two binaries
#   OUT/lib/*.so*                    every shared library `ldd pmp-torch` resolves outside the
#                                    system's directories, i.e. the torch wheel's libtorch_cpu,
#                                    libc10, libgomp and the CUDA runtime stubs it links
#                                    (libcupti, libcudart), dereferenced
# Used by deploy/Dockerfile's source stage and by scripts/compose-test.sh (the prebuilt stage).
#
# usage: deploy/collect-binaries.sh TARGET_DIR OUT_DIR      (TARGET_DIR: e.g. target/release)
set -euo pipefail

if [[ $# -ne 2 ]]; then
    echo "usage: $0 TARGET_DIR OUT_DIR" >&2
    exit 2
fi
src=$1
out=$2

for exe in pmp pmp-torch; do
    if [[ ! -x $src/$exe ]]; then
        echo "error: $src/$exe is missing: build it first (make release)" >&2
        exit 1
    fi
done

rm -rf "$out"
mkdir -p "$out/bin" "$out/lib"

# Hard links where the file system allows it (libtorch_cpu alone is ~440 MB), copies otherwise.
put() {
    cp -lf "$1" "$2" 2>/dev/null || cp -f "$1" "$2"
}

for exe in pmp pmp-torch; do
    put "$src/$exe" "$out/bin/$exe"
done

# ldd lists the whole closure. Libraries from the system's directories come with the base image
# (libc, libstdc++, libgcc_s, libm, ...); everything else is shipped.
libs=$(ldd "$src/pmp-torch")
if grep -q 'not found' <<<"$libs"; then
    echo "error: unresolved libraries of $src/pmp-torch:" >&2
    grep 'not found' <<<"$libs" >&2
    exit 1
fi
n=0
while read -r name arrow path _; do
    [[ $arrow == "=>" && $path == /* ]] || continue
    case $path in
    /lib/* | /lib64/* | /usr/lib/* | /usr/lib64/*) continue ;;
    esac
    real=$(readlink -f "$path")
    put "$real" "$out/lib/$name"
    n=$((n + 1))
done <<<"$libs"

for need in libtorch_cpu.so libc10.so; do
    if [[ ! -e $out/lib/$need ]]; then
        echo "error: $need was not among the libraries of $src/pmp-torch" >&2
        exit 1
    fi
done
echo "collected 2 binaries and $n libraries into $out ($(du -shL "$out" | cut -f1))"
