//! Training (see below).
