//! Images (renders, masks, imported captures; PNG or JPEG, told apart by their first bytes):
//! decoding never panics and never allocates for an absurd claimed size.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = geom::io::decode_image(data, "fuzz image");
});
