//! Datasets: readers for the evaluation pair lists.

pub mod pairs;
