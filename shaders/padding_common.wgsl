// Where padded index `i` of an axis of length `n` reads for padding `mode` (0 zeros, 1 reflect,
// 2 replicate, 3 circular, as torch's F.pad names them: reflect reads index 1 for -1, replicate
// clamps, circular wraps), or -1 for a zero (pulled in with `//#include padding_common`). One
// cell of padding on each side (n >= 2 for reflect).
fn pad_index(i: i32, n: i32, mode: u32) -> i32 {
    if (i >= 0 && i < n) {
        return i;
    }
    switch (mode) {
        case 1u: {
            return select(2 * (n - 1) - i, -i, i < 0);
        }
        case 2u: {
            return clamp(i, 0, n - 1);
        }
        case 3u: {
            return select(i - n, i + n, i < 0);
        }
        default: {
            return -1;
        }
    }
}
