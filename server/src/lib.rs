//! worldfly-server library (not yet: see issue 6).
