#!/usr/bin/env bash
# Link-time panic check of the C library. Builds libqqslam_capi.a with the
# `panic-check` feature (a panic handler that calls an undefined symbol) and
# links it into an empty C program that keeps every exported `qqslam_*`
# function, with unused sections removed (--gc-sections). The link succeeds
# only if no panic is reachable from an exported function. Otherwise the
# script lists, per function, the sections that survive the garbage
# collection and still reference a panicking function of `core`: the panic
# paths that remain. Exit status 0 unless `--strict` is given and some remain.
# Needs cc, ar/nm/readelf and c++filt (binutils).
set -euo pipefail
cd "$(dirname "$0")/.."
strict=0
[ "${1:-}" = "--strict" ] && strict=1
target=target/capi-panic
cargo build --release --quiet --features panic-check --manifest-path capi/Cargo.toml --target-dir "$target"
lib="$target/release/libqqslam_capi.a"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

nm -g --defined-only "$lib" 2>/dev/null | awk '$2 == "T" && $3 ~ /^qqslam_/ { print $3 }' | sort -u > "$work/exports"
keep=()
while read -r s; do keep+=("-Wl,--undefined=$s"); done < "$work/exports"
echo 'int main(void) { return 0; }' > "$work/main.c"
if cc -no-pie -o "$work/check" "$work/main.c" "${keep[@]}" -Wl,--gc-sections "$lib" -lm 2> "$work/link.err"; then
    echo "panic check: no panic is reachable from the $(wc -l < "$work/exports") exported functions"
    exit 0
fi
if ! grep -q qqslam_capi_reachable_panic "$work/link.err"; then
    cat "$work/link.err" >&2
    echo "panic check: the check program failed to link for another reason" >&2
    exit 2
fi

# Which sections reference panics and survive the collection.
echo 'void qqslam_capi_reachable_panic(void) { for (;;) {} } int main(void) { return 0; }' > "$work/stub.c"
cc -no-pie -o "$work/check" "$work/stub.c" "${keep[@]}" -Wl,--gc-sections -Wl,--print-gc-sections "$lib" -lm 2> "$work/gc"
readelf -rW "$lib" > "$work/rel" 2>/dev/null
awk -v gc="$work/gc" '
    BEGIN {
        while ((getline l < gc) > 0)
            if (match(l, /removing unused section .[^ ]+. in file .[^(]*\(/)) {
                split(l, q, "'"'"'"); f = q[4]; sub(/^[^(]*\(/, "", f); sub(/\)$/, "", f)
                removed[f SUBSEP q[2]] = 1
            }
    }
    /^File: / { f = $2; sub(/^[^(]*\(/, "", f); sub(/\):?$/, "", f); next }
    /^Relocation section / { s = $3; gsub(/'"'"'/, "", s); sub(/^\.rela/, "", s); next }
    s ~ /^\.text/ && !((f SUBSEP s) in removed) && NF >= 5 &&
        $5 ~ /panicking|slice_index_fail|len_mismatch_fail|unwrap_failed|expect_failed|str_index_overflow_fail|slice_error_fail/ {
        fn = s; sub(/^\.text\.(unlikely\.)?/, "", fn); hit[fn] = 1
    }
    END { for (h in hit) print h }
' "$work/rel" | c++filt | sed -E 's/::h[0-9a-f]{16}$//' |
    # The panicking functions themselves are not sites.
    grep -vE '^core(\[[0-9a-f]+\])?::(panicking::|slice::index::slice_index_fail|slice::copy_from_slice_impl::len_mismatch_fail)' |
    sort -u > "$work/sites"
n=$(wc -l < "$work/sites")
echo "panic check: panics remain reachable from the exported functions, in $n functions; per module:"
sed -E 's/^<//; s/^(core)\[[0-9a-f]+\]/\1/' "$work/sites" | awk -F'::' '{ print "  " $1 "::" $2 (NF > 3 ? "::" $3 : "") }' | sort | uniq -c | sort -rn
echo "the functions:"
sed 's/^/  /' "$work/sites"
[ "$strict" = 1 ] && exit 1
exit 0
