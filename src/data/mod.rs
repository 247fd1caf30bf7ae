//! Datasets: readers for the evaluation pair lists.

pub mod labels;
pub mod pairs;
pub mod synthetic;
