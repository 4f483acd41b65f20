//! perception (being written).
