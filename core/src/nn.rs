//! Dense layers for tiny MLPs.
