//! Where weights come from: a local directory, a Hugging Face repo id, or the offline cache.
