//! The weights loader, with every stage's host-side checks, on arbitrary bytes: any input must
//! give checked weights or an error naming the fault, never a panic.
#![no_main]

use cobevmoe::model::{ModelWeights, Weights};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(w) = Weights::from_bytes(data) {
        let _ = ModelWeights::load(&w);
    }
});
