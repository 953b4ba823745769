//! The frozen DINOv3 teacher and its preprocessing.
