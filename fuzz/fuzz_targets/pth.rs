#![no_main]
//! `cargo fuzz run pth`: see `../entries.rs`.

#[path = "../entries.rs"]
mod entries;

libfuzzer_sys::fuzz_target!(|data: &[u8]| entries::pth(data));
