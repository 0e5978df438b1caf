//! Guidance benchmarks (under construction).
fn main() {}
