//! Training: the training cache of synthetic pairs, the paper's losses, Adam, and the loop that
//! `train` and `distill` share (`run`).

pub mod adam;
pub mod cache;
pub mod centers;
pub mod distill;
pub mod loss;
mod run;
pub mod student;
pub mod trainer;
