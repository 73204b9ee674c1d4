pub mod vlnce;
