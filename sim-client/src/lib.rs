//! The Urban Canyon Traversal simulator (not yet: see issue 3).
