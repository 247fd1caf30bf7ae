#![no_main]
//! `cargo fuzz run weights`: see `../entries.rs`.

#[path = "../entries.rs"]
mod entries;

libfuzzer_sys::fuzz_target!(|data: &[u8]| entries::weights(data));
