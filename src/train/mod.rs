//! Training: the optimiser with savable state and its schedule ([`optim`]).

pub mod optim;
