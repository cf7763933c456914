//! Integration tests, one binary so libtorch links once.

mod cli;
mod deploy;
mod learning;
mod ngsim;
mod services;
