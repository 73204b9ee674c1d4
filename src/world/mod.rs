pub mod capture;
pub mod vlnce;
