//! Small byte-level helpers shared by the protocol parsers: strict number parsing of ASCII
//! fields (no overflow, no sign where none is allowed), hex, and searching.

/// An unsigned decimal field: ASCII digits only, at most 19 of them, so it cannot overflow.
pub(crate) fn parse_u64(field: &[u8]) -> Option<u64> {
    if field.is_empty() || field.len() > 19 || !field.iter().all(u8::is_ascii_digit) {
        return None;
    }
    field.iter().try_fold(0u64, |acc, &d| {
        acc.checked_mul(10)?.checked_add(u64::from(d - b'0'))
    })
}

pub(crate) fn parse_u32(field: &[u8]) -> Option<u32> {
    parse_u64(field).and_then(|v| u32::try_from(v).ok())
}

pub(crate) fn parse_u8(field: &[u8]) -> Option<u8> {
    parse_u64(field).and_then(|v| u8::try_from(v).ok())
}

/// A signed decimal field: an optional `-` or `+` and digits.
pub(crate) fn parse_i64(field: &[u8]) -> Option<i64> {
    let (negative, digits) = match field.first() {
        Some(b'-') => (true, &field[1..]),
        Some(b'+') => (false, &field[1..]),
        _ => (false, field),
    };
    let magnitude = i64::try_from(parse_u64(digits)?).ok()?;
    Some(if negative { -magnitude } else { magnitude })
}

pub(crate) fn parse_i32(field: &[u8]) -> Option<i32> {
    parse_i64(field).and_then(|v| i32::try_from(v).ok())
}

/// A finite decimal number (`-0.03`, `12`, `1.5e3`); at most 32 bytes.
pub(crate) fn parse_f64(field: &[u8]) -> Option<f64> {
    if field.is_empty() || field.len() > 32 {
        return None;
    }
    let text = std::str::from_utf8(field).ok()?;
    // Rust accepts "inf" and "NaN"; a modem never sends them.
    if !text
        .bytes()
        .all(|b| b.is_ascii_digit() || matches!(b, b'-' | b'+' | b'.' | b'e' | b'E'))
    {
        return None;
    }
    text.parse::<f64>().ok().filter(|v| v.is_finite())
}

pub(crate) fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    if needle.is_empty() || haystack.len() < needle.len() {
        return None;
    }
    haystack.windows(needle.len()).position(|w| w == needle)
}

const HEX: &[u8; 16] = b"0123456789ABCDEF";

/// Upper-case hex, as the WHOI modems write it.
pub(crate) fn hex_encode(bytes: &[u8]) -> String {
    let mut out = String::with_capacity(bytes.len() * 2);
    for &b in bytes {
        out.push(HEX[usize::from(b >> 4)] as char);
        out.push(HEX[usize::from(b & 0xF)] as char);
    }
    out
}

fn hex_digit(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    }
}

/// Either case; `None` on an odd length or a non-hex byte.
pub(crate) fn hex_decode(text: &[u8]) -> Option<Vec<u8>> {
    if text.len() % 2 != 0 {
        return None;
    }
    text.chunks_exact(2)
        .map(|pair| Some(hex_digit(pair[0])? << 4 | hex_digit(pair[1])?))
        .collect()
}

/// Printable ASCII (and tab): what a reply or a value line may hold.
pub(crate) fn is_text(bytes: &[u8]) -> bool {
    bytes
        .iter()
        .all(|&b| b == b'\t' || (0x20..0x7F).contains(&b))
}

/// Lossless for text, escaped for anything else: for error messages and logs.
pub(crate) fn show(bytes: &[u8]) -> String {
    bytes.escape_ascii().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_parse_strictly() {
        assert_eq!(parse_u64(b"0"), Some(0));
        assert_eq!(parse_u64(b"18446744073709551615"), None, "20 digits");
        assert_eq!(
            parse_u64(b"9999999999999999999"),
            Some(9_999_999_999_999_999_999)
        );
        assert_eq!(parse_u64(b""), None);
        assert_eq!(parse_u64(b"+1"), None);
        assert_eq!(parse_u8(b"255"), Some(255));
        assert_eq!(parse_u8(b"256"), None);
        assert_eq!(parse_i32(b"-40"), Some(-40));
        assert_eq!(parse_i32(b"-"), None);
        assert_eq!(parse_i32(b"3000000000"), None);
        assert_eq!(parse_f64(b"0.03"), Some(0.03));
        assert_eq!(parse_f64(b"-1.50"), Some(-1.5));
        assert_eq!(parse_f64(b"inf"), None);
        assert_eq!(parse_f64(b"1e999"), None);
        assert_eq!(parse_f64(b"1,2"), None);
    }

    #[test]
    fn hex_round_trips_and_refuses_bad_digits() {
        let bytes = [0x00, 0x1F, 0xA5, 0xFF];
        assert_eq!(hex_encode(&bytes), "001FA5FF");
        assert_eq!(hex_decode(b"001fa5FF").unwrap(), bytes);
        assert_eq!(hex_decode(b"ABC"), None);
        assert_eq!(hex_decode(b"0G"), None);
        assert_eq!(hex_decode(b"").unwrap(), Vec::<u8>::new());
    }
}
