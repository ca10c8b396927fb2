#!/usr/bin/env bash
# Link-time panic check of the C library. Builds libqqslam_capi.a with the
# `panic-check` feature (a panic handler that calls an undefined symbol) and
# links it into an empty C program that keeps every exported `qqslam_*`
# function, with unused sections removed (--gc-sections). The link succeeds
# only if no panic is reachable from an exported function. Otherwise the
# script lists the functions kept in the link (read from its map) that still
# call a panicking function of `core`, with their sites by kind: the panic
# paths that remain.
#   --sites        also the source line of every site (addr2line)
#   --proof FILE   fail unless FILE has a table row for every such function
#                  (docs/PANICS.md: why none of them can trigger)
#   --strict       fail if any remain
# Needs cc, nm/readelf/addr2line and c++filt (binutils).
set -euo pipefail
cd "$(dirname "$0")/.."
strict=0
sites=0
proof=
while [ $# -gt 0 ]; do
    case "$1" in
        --strict) strict=1 ;;
        --sites) sites=1 ;;
        --proof) proof="$2"; shift ;;
        *) echo "usage: $0 [--strict] [--sites] [--proof docs/PANICS.md]" >&2; exit 2 ;;
    esac
    shift
done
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

# Which sections reference panics and are kept in the link: the link map's
# input sections (duplicate COMDAT copies and collected sections are not in it).
echo 'void qqslam_capi_reachable_panic(void) { for (;;) {} } int main(void) { return 0; }' > "$work/stub.c"
cc -no-pie -o "$work/check" "$work/stub.c" "${keep[@]}" -Wl,--gc-sections -Wl,-Map="$work/map" "$lib" -lm
awk '
    /^Linker script and memory map/ { on = 1; next }
    !on { next }
    pending != "" { f = $3; sub(/^[^(]*\(/, "", f); sub(/\)$/, "", f); print f "\t" pending "\t" $1; pending = ""; next }
    /^ \.text/ {
        if (NF >= 4) { f = $4; sub(/^[^(]*\(/, "", f); sub(/\)$/, "", f); print f "\t" $1 "\t" $2 }
        else pending = $1
    }
' "$work/map" > "$work/kept"
readelf -rW "$lib" > "$work/rel" 2>/dev/null
# Demangled names without hashes; `<T as Trait>::f` loses its outer brackets.
demangle() {
    c++filt | sed -E 's/::h[0-9a-f]{16}//g; s/\[[0-9a-f]+\]//g; s/^<//; s/>::([^<>]*\t)/::\1/'
}
# The panicking functions themselves are not sites.
not_a_panic_function() {
    grep -vE '^core::(panicking::|slice::index::slice_index_fail|slice::copy_from_slice_impl::len_mismatch_fail)' || true
}
# One line per (function, panicking callee) reference of a surviving section.
awk -v kept="$work/kept" '
    function kind(t) {
        if (t ~ /panic_bounds_check/) return "index"
        if (t ~ /slice_index_fail|slice_error_fail/) return "range"
        if (t ~ /len_mismatch_fail/) return "length"
        if (t ~ /div_by_zero|rem_by_zero/) return "div0"
        if (t ~ /overflow/) return "overflow"
        if (t ~ /unwrap_failed|expect_failed/) return "unwrap"
        return "assert"
    }
    function hex(h,    i, v) {
        sub(/^0x/, "", h); v = 0
        for (i = 1; i <= length(h); i++) v = v * 16 + index("0123456789abcdef", substr(tolower(h), i, 1)) - 1
        return v
    }
    BEGIN {
        while ((getline l < kept) > 0) { split(l, q, "\t"); live[q[1] SUBSEP q[2]] = q[3] }
    }
    /^File: / { f = $2; sub(/^[^(]*\(/, "", f); sub(/\):?$/, "", f); next }
    /^Relocation section / { s = $3; gsub(/'"'"'/, "", s); sub(/^\.rela/, "", s); next }
    ((f SUBSEP s) in live) && NF >= 5 &&
        $5 ~ /panicking|slice_index_fail|len_mismatch_fail|unwrap_failed|expect_failed|str_index_overflow_fail|slice_error_fail/ {
        fn = s; sub(/^\.text\.(unlikely\.)?/, "", fn)
        print fn "\t" kind($5)
        printf "0x%x\t%s\t%s\n", hex(live[f SUBSEP s]) + hex($1), fn, kind($5) > (work "/addrs")
    }
' work="$work" "$work/rel" | demangle | not_a_panic_function |
    awk -F'\t' '{
        n[$1 SUBSEP $2]++; fns[$1] = 1
    }
    END {
        for (f in fns) {
            line = f "\t"
            split("index range length div0 overflow unwrap assert", ks, " ")
            for (i = 1; i <= 7; i++) if ((f SUBSEP ks[i]) in n) line = line (line ~ /\t$/ ? "" : " ") n[f SUBSEP ks[i]] " " ks[i]
            print line
        }
    }' | sort > "$work/sites"
cut -f1 "$work/sites" > "$work/names"
n=$(wc -l < "$work/sites")
echo "panic check: panics remain reachable from the exported functions, in $n functions; per module:"
awk -F'::' '{ print "  " $1 "::" $2 (NF > 3 ? "::" $3 : "") }' "$work/names" | sort | uniq -c | sort -rn
echo "the functions, with their panic sites (index: a[i]; range: a[i..j]; length: copy_from_slice;"
echo "div0: integer / or %; assert: assert!, unwrap with a message, explicit panic):"
awk -F'\t' '{ printf "  %-72s %s\n", $1, $2 }' "$work/sites"

# --sites: the source line of every panic site, innermost frame in this
# repository (the inlined standard-library frames are skipped).
if [ "$sites" = 1 ]; then
    echo "the panic sites, per function (source line in this repository, kind):"
    cut -f1 "$work/addrs" | addr2line -e "$work/check" -a -i -C > "$work/lines"
    awk -F'\t' -v root="$PWD/" -v lines="$work/lines" '
        { fn[NR] = $2; kind[NR] = $3 }
        END {
            b = 0
            while ((getline l < lines) > 0) {
                if (l ~ /^0x[0-9a-f]+$/) { b++; continue }
                if (!(b in lib) && l ~ /\/library\//) { sub(/^.*\/library\//, "", l); sub(/ \(discriminator [0-9]+\)/, "", l); lib[b] = "standard library " l; continue }
                if (!(b in at) && index(l, root) == 1) { sub(/ \(discriminator [0-9]+\)/, "", l); at[b] = substr(l, length(root) + 1) }
            }
            for (i = 1; i <= NR; i++)
                print fn[i] "\t" ((i in at) ? at[i] : (i in lib) ? lib[i] : "?") " " kind[i]
        }' "$work/addrs" | demangle | not_a_panic_function | sort -u | awk -F'\t' '$1 != last { print "  " $1; last = $1 } { print "      " $2 }'
fi

# Every remaining function must be examined in the proof document, and the
# document must not keep functions that no longer have a panic path.
if [ -n "$proof" ]; then
    { grep -oE '^\| `[^`]+`' "$proof" || true; } | sed -E 's/^\| `//; s/`$//' | sort -u > "$work/documented"
    missing=$(comm -23 "$work/names" "$work/documented")
    stale=$(comm -13 "$work/names" "$work/documented")
    if [ -n "$stale" ]; then
        echo "panic check: $proof lists functions that no longer have a panic path:"
        echo "$stale" | sed 's/^/  /'
    fi
    if [ -n "$missing" ]; then
        echo "panic check: these functions have a panic path that $proof does not examine:" >&2
        echo "$missing" | sed 's/^/  /' >&2
        # What is inlined, and so which functions appear, depends on the compiler.
        examined=$(grep -oE 'Examined with rustc [0-9.]+' "$proof" | awk '{ print $4 }' || true)
        current=$(rustc --version | awk '{ print $2 }')
        if [ "$examined" != "$current" ]; then
            echo "panic check: $proof was examined with rustc ${examined:-?}, this is rustc $current: not failing" >&2
            exit 0
        fi
        exit 1
    fi
    echo "panic check: every remaining panic path is examined in $proof"
fi
[ "$strict" = 1 ] && exit 1
exit 0
