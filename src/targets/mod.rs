//! The on-disk format of extracted teacher targets: safetensors shards and a manifest.
