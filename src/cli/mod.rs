//! The binary's own modules: the command grammar and the commands whose glue is longer than a
//! few lines. What they do beyond arguments and output is library code.

pub(crate) mod args;
pub(crate) mod experiment;
pub(crate) mod fuzz;
pub(crate) mod search;
pub(crate) mod train;
