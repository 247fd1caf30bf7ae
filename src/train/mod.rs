//! Training: the training cache of synthetic pairs, the paper's losses, Adam, and the loop.

pub mod adam;
pub mod cache;
pub mod centers;
pub mod distill;
pub mod loss;
pub mod student;
pub mod trainer;
