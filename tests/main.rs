//! The integration tests as one binary: each module was a test file of its own, and one binary
//! links once and compiles the shared helpers (`common`) once, where fourteen binaries took
//! most of the test build. `extractor_registry` stays a binary of its own: it registers an
//! extractor in the process-wide registry.

mod common;

mod cli;
mod collection;
mod dev_sets;
mod features;
mod fuzz_corpus;
mod geometry;
mod hostile;
mod jpeg_corpus;
mod kill;
mod localize;
mod model;
mod pretrained;
mod sift;
mod train;
mod turns;
