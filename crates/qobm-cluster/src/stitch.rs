//! Registration and blending of neighbouring fields into one image.
