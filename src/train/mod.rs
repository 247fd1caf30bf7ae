//! Training: the paper's losses (the trainer itself is not written yet).

pub mod loss;
