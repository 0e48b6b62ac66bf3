#!/bin/sh
# RUSTC_WRAPPER for fuzz builds on stable Rust that share the main workspace's compiled
# dependencies (docs/reliability.md, "Fuzzing"): the project's crates and the fuzz targets get
# libFuzzer's coverage instrumentation (what `cargo fuzz` adds, less AddressSanitizer, which
# needs nightly and every crate rebuilt), `--cfg fuzzing`, debug assertions and overflow checks;
# every other crate is compiled exactly as in the main build, so cargo reuses it.
rustc="$1"
shift
name=""
prev=""
for a in "$@"; do
    [ "$prev" = "--crate-name" ] && name="$a"
    prev="$a"
done
case "$name" in
    hyperdet_data | hyperdet_det | hyperdet_gen | hyperdet_train | hyperdet_fuzz | \
        pcd_parse | truckscenes_tables | cloud_cache | checkpoint | submission | experiment_config)
        exec "$rustc" "$@" -Cpasses=sancov-module \
            -Cllvm-args=-sanitizer-coverage-level=4 \
            -Cllvm-args=-sanitizer-coverage-inline-8bit-counters \
            -Cllvm-args=-sanitizer-coverage-pc-table \
            -Cllvm-args=-sanitizer-coverage-trace-compares \
            --cfg fuzzing -Cdebug-assertions -Coverflow-checks=on
        ;;
esac
exec "$rustc" "$@"
