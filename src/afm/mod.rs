//! AFM profile files: readers for the formats researchers have, one `open` entry point, and
//! the preprocessing that turns a scan into 1D profiles for `physics`.
