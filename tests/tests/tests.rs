//! Integration tests, one binary so libtorch links once.

mod cli;
mod learning;
mod ngsim;
mod services;
