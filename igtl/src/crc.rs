//! The body CRC: CRC-64/ECMA-182 (polynomial 0x42F0E1EBA9EA3693, MSB first, initial value
//! 0, no final XOR), table-driven 16 bytes at a time in four independent lanes.

/// CRC tables of ECMA-182's polynomial 0x42F0E1EBA9EA3693 (MSB first), sliced by 16:
/// `T[0][b]` is byte `b`'s CRC, `T[k][b]` the same byte followed by `k` zero bytes, so
/// sixteen bytes are folded in per step (an IMAGE's pixels are most of every body).
static CRC_TABLES: [[u64; 256]; 16] = {
    let mut t = [[0u64; 256]; 16];
    let mut i = 0;
    while i < 256 {
        let mut c = (i as u64) << 56;
        let mut k = 0;
        while k < 8 {
            c = if c & (1 << 63) != 0 {
                (c << 1) ^ 0x42F0_E1EB_A9EA_3693
            } else {
                c << 1
            };
            k += 1;
        }
        t[0][i] = c;
        i += 1;
    }
    let mut k = 1;
    while k < 16 {
        let mut i = 0;
        while i < 256 {
            let prev = t[k - 1][i];
            t[k][i] = (prev << 8) ^ t[0][(prev >> 56) as usize];
            i += 1;
        }
        k += 1;
    }
    t
};

/// The polynomial without its x⁶⁴ term.
const POLY: u64 = 0x42F0_E1EB_A9EA_3693;

/// `a · b mod P` in GF(2)[x] (bit 63 the x⁶³ coefficient, as the CRC register holds it).
const fn mulmod(a: u64, b: u64) -> u64 {
    let mut r = 0u64;
    let mut i = 64;
    while i > 0 {
        i -= 1;
        r = if r & (1 << 63) != 0 {
            (r << 1) ^ POLY
        } else {
            r << 1
        };
        if (b >> i) & 1 == 1 {
            r ^= a;
        }
    }
    r
}

/// The CRC register after `n` more zero bytes: `crc · x^(8n) mod P` (with `crc` = 1,
/// `x^(8n) mod P`: the folding constants).
const fn shift_zeros(crc: u64, n: usize) -> u64 {
    let (mut result, mut base, mut k) = (1u64, 2u64, 8 * n as u64);
    while k > 0 {
        if k & 1 == 1 {
            result = mulmod(result, base);
        }
        base = mulmod(base, base);
        k >>= 1;
    }
    mulmod(crc, result)
}

/// Sixteen bytes folded into `crc`.
#[inline(always)]
fn step16(crc: u64, c: &[u8]) -> u64 {
    let t = &CRC_TABLES;
    let fold = |x: u64, base: usize| {
        t[base + 7][(x >> 56) as usize]
            ^ t[base + 6][(x >> 48) as u8 as usize]
            ^ t[base + 5][(x >> 40) as u8 as usize]
            ^ t[base + 4][(x >> 32) as u8 as usize]
            ^ t[base + 3][(x >> 24) as u8 as usize]
            ^ t[base + 2][(x >> 16) as u8 as usize]
            ^ t[base + 1][(x >> 8) as u8 as usize]
            ^ t[base][x as u8 as usize]
    };
    let mut hi = [0u8; 8];
    let mut lo = [0u8; 8];
    hi.copy_from_slice(&c[..8]);
    lo.copy_from_slice(&c[8..16]);
    fold(crc ^ u64::from_be_bytes(hi), 8) ^ fold(u64::from_be_bytes(lo), 0)
}

fn crc64_serial(data: &[u8], mut crc: u64) -> u64 {
    let mut chunks = data.chunks_exact(16);
    for c in &mut chunks {
        crc = step16(crc, c);
    }
    for &b in chunks.remainder() {
        crc = CRC_TABLES[0][(b ^ (crc >> 56) as u8) as usize] ^ (crc << 8);
    }
    crc
}

/// The body CRC: ECMA-182, MSB first, no reflection, no final XOR; `crc` is 0 to start
/// and the previous value to continue over a body read in parts. On x86-64 with PCLMULQDQ
/// (every x86-64 CPU since 2010) a long buffer is folded 64 bytes at a time by carry-less
/// multiplication ([`clmul`]); elsewhere by the tables ([`crc64_tables`]).
pub fn crc64(data: &[u8], crc: u64) -> u64 {
    #[cfg(target_arch = "x86_64")]
    if data.len() >= clmul::MIN_LEN && clmul::available() {
        return clmul::crc64(data, crc);
    }
    crc64_tables(data, crc)
}

/// [`crc64`] by the tables: a long buffer is folded as four lanes at once (independent
/// chains keep the core busy) and the lanes joined by the CRC's linearity:
/// `crc(A‖B) = crc(A) · x^(8|B|) ⊕ crc(B)` (no initial value or final XOR).
pub fn crc64_tables(data: &[u8], crc: u64) -> u64 {
    const LANES: usize = 4;
    let lane = data.len() / LANES / 16 * 16;
    if lane < 1024 {
        return crc64_serial(data, crc);
    }
    let (a, rest) = data.split_at(lane);
    let (b, rest) = rest.split_at(lane);
    let (c, rest) = rest.split_at(lane);
    let (d, tail) = rest.split_at(lane);
    let mut r = [crc, 0, 0, 0];
    let lanes = a
        .chunks_exact(16)
        .zip(b.chunks_exact(16))
        .zip(c.chunks_exact(16).zip(d.chunks_exact(16)));
    for ((a, b), (c, d)) in lanes {
        r[0] = step16(r[0], a);
        r[1] = step16(r[1], b);
        r[2] = step16(r[2], c);
        r[3] = step16(r[3], d);
    }
    let joined = r[1..]
        .iter()
        .fold(r[0], |acc, &next| shift_zeros(acc, lane) ^ next);
    crc64_serial(tail, joined)
}

/// Folding by carry-less multiplication (the method of Intel's white paper "Fast CRC
/// Computation for Generic Polynomials Using PCLMULQDQ", 2009, MSB-first form; written here
/// from the algebra, not from its code). The message so far is kept as a 128-bit
/// polynomial `X` congruent to it mod P. Appending 128 bits `B` makes it
/// `X · x¹²⁸ + B ≡ X_hi · (x¹⁹² mod P) + X_lo · (x¹²⁸ mod P) + B`, two 64 × 64-bit
/// carry-less products, no reduction; four such chains run at once 512 bits apart
/// (constants x⁵⁷⁶, x⁵¹² mod P) and are folded into one at the end. The CRC is then
/// `X · x⁶⁴ mod P`, which is the table CRC of X's sixteen bytes from 0. The register to
/// continue from is added into the first eight bytes, as the table step does.
#[cfg(target_arch = "x86_64")]
mod clmul {
    use core::arch::x86_64::{
        __m128i, _mm_clmulepi64_si128, _mm_extract_epi64, _mm_set_epi64x, _mm_xor_si128,
    };

    use super::{crc64_serial, shift_zeros};

    /// Below this the tables are as fast.
    pub const MIN_LEN: usize = 256;

    // x^576, x^512, x^192, x^128 mod P: 72, 64, 24 and 16 zero bytes.
    const K576: i64 = shift_zeros(1, 72) as i64;
    const K512: i64 = shift_zeros(1, 64) as i64;
    const K192: i64 = shift_zeros(1, 24) as i64;
    const K128: i64 = shift_zeros(1, 16) as i64;

    pub fn available() -> bool {
        std::is_x86_feature_detected!("pclmulqdq") && std::is_x86_feature_detected!("sse4.1")
    }

    pub fn crc64(data: &[u8], crc: u64) -> u64 {
        // The only unsafe code of the crate: calling a function compiled for PCLMULQDQ and
        // SSE4.1 (its body is safe code).
        #[allow(unsafe_code)]
        // SAFETY: `available()` (the caller's condition) found both features on this CPU.
        unsafe {
            fold(data, crc)
        }
    }

    /// Sixteen bytes as a 128-bit polynomial, the first byte highest.
    #[target_feature(enable = "pclmulqdq,sse4.1")]
    fn block(b: &[u8]) -> __m128i {
        let mut hi = [0u8; 8];
        let mut lo = [0u8; 8];
        hi.copy_from_slice(&b[..8]);
        lo.copy_from_slice(&b[8..16]);
        _mm_set_epi64x(i64::from_be_bytes(hi), i64::from_be_bytes(lo))
    }

    /// `X · x^b`, not reduced: `X_hi · k_hi ⊕ X_lo · k_lo` with `k = (x^(b+64), x^b) mod P`.
    #[target_feature(enable = "pclmulqdq,sse4.1")]
    fn fold_by(x: __m128i, k: __m128i) -> __m128i {
        // 0x11: the high halves (X_hi · k_hi); 0x00: the low halves (X_lo · k_lo).
        _mm_xor_si128(
            _mm_clmulepi64_si128::<0x11>(x, k),
            _mm_clmulepi64_si128::<0x00>(x, k),
        )
    }

    #[target_feature(enable = "pclmulqdq,sse4.1")]
    fn fold(data: &[u8], crc: u64) -> u64 {
        let k512 = _mm_set_epi64x(K576, K512);
        let k128 = _mm_set_epi64x(K192, K128);
        let whole = data.len() / 64 * 64;
        let (body, tail) = data.split_at(whole);
        let mut chunks = body.chunks_exact(64);
        let Some(first) = chunks.next() else {
            return crc64_serial(data, crc);
        };
        let mut x = [
            _mm_xor_si128(block(&first[..16]), _mm_set_epi64x(crc as i64, 0)),
            block(&first[16..32]),
            block(&first[32..48]),
            block(&first[48..64]),
        ];
        for c in chunks {
            for (lane, b) in x.iter_mut().zip(c.chunks_exact(16)) {
                *lane = _mm_xor_si128(fold_by(*lane, k512), block(b));
            }
        }
        let mut acc = x[0];
        for lane in &x[1..] {
            acc = _mm_xor_si128(fold_by(acc, k128), *lane);
        }
        let hi = _mm_extract_epi64::<1>(acc) as u64;
        let lo = _mm_extract_epi64::<0>(acc) as u64;
        let mut bytes = [0u8; 16];
        bytes[..8].copy_from_slice(&hi.to_be_bytes());
        bytes[8..].copy_from_slice(&lo.to_be_bytes());
        // X · x⁶⁴ mod P, then the bytes after the last 64.
        crc64_serial(tail, crc64_serial(&bytes, 0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_is_ecma_182() {
        // The catalogue's check value of CRC-64/ECMA-182 (MSB first, init 0, no XOR out).
        assert_eq!(crc64(b"123456789", 0), 0x6C40_DF5F_0B49_7347);
        let (a, b) = b"123456789".split_at(4);
        assert_eq!(crc64(b, crc64(a, 0)), 0x6C40_DF5F_0B49_7347);
        // Sixteen bytes at a time is the byte-at-a-time CRC, at any split.
        let data: Vec<u8> = (0..1000u32).map(|i| (i * 7 + i / 13) as u8).collect();
        let bytewise = data.iter().fold(0u64, |crc, &b| {
            CRC_TABLES[0][(b ^ (crc >> 56) as u8) as usize] ^ (crc << 8)
        });
        for split in [0, 1, 5, 8, 13, 16, 17, 999] {
            let (a, b) = data.split_at(split);
            assert_eq!(crc64(b, crc64(a, 0)), bytewise, "split at {split}");
        }
        // Long buffers go in four lanes joined by the CRC's linearity: the same answer at
        // every length and continuation.
        let big: Vec<u8> = (0..70_001u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
            .collect();
        for n in [255, 256, 257, 319, 320, 4096, 4111, 65_536, 70_001] {
            for start in [0u64, 0x0123_4567_89AB_CDEF] {
                let want = big[..n].iter().fold(start, |crc, &b| {
                    CRC_TABLES[0][(b ^ (crc >> 56) as u8) as usize] ^ (crc << 8)
                });
                assert_eq!(crc64(&big[..n], start), want, "{n} bytes from {start:#x}");
            }
        }
    }

    /// The carry-less folding is the table CRC at every length from 0 to 1 100 bytes (every
    /// tail after the last 64 bytes, every count of 64-byte blocks up to 17) and continuing
    /// from any register.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn clmul_folding_is_the_table_crc() {
        assert!(
            clmul::available(),
            "this CPU has no PCLMULQDQ: the tables serve"
        );
        let big: Vec<u8> = (0..1100u32)
            .map(|i| (i.wrapping_mul(2_246_822_519) >> 11) as u8)
            .collect();
        for n in 0..=big.len() {
            for start in [0u64, u64::MAX, 0x8000_0000_0000_0001] {
                assert_eq!(
                    clmul::crc64(&big[..n], start),
                    crc64_tables(&big[..n], start),
                    "{n} bytes from {start:#x}"
                );
            }
        }
        assert_eq!(clmul::crc64(b"123456789", 0), 0x6C40_DF5F_0B49_7347);
    }
}
