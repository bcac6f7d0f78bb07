//! Trajectory id ranges as the commands take them (`0-9,12,20-24`): parsed into sets, and
//! sets written back in the shortest such form.

use super::error::DataError;
use std::collections::BTreeSet;

/// Parses `0-9,12,20-24` into the set of ids it names.
pub fn parse_id_ranges(spec: &str) -> Result<BTreeSet<u64>, DataError> {
    let err = |why: String| DataError::RangeSyntax {
        spec: spec.to_string(),
        why,
    };
    let mut out = BTreeSet::new();
    if spec.trim().is_empty() {
        return Err(err("it is empty".into()));
    }
    for part in spec.split(',') {
        let part = part.trim();
        let num = |s: &str| {
            s.trim()
                .parse::<u64>()
                .map_err(|_| err(format!("`{s}` is not a non-negative integer")))
        };
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (num(a)?, num(b)?);
                if a > b {
                    return Err(err(format!("range `{part}` runs backwards")));
                }
                if b - a > 10_000_000 {
                    return Err(err(format!("range `{part}` is implausibly large")));
                }
                out.extend(a..=b);
            }
            None => {
                out.insert(num(part)?);
            }
        }
    }
    Ok(out)
}

/// Formats a set of ids compactly as ranges (`0-9,12`).
pub fn format_id_ranges(ids: &BTreeSet<u64>) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut iter = ids.iter().copied().peekable();
    while let Some(start) = iter.next() {
        let mut end = start;
        while iter.peek() == Some(&(end + 1)) {
            end = iter.next().expect("peeked");
        }
        parts.push(if start == end {
            start.to_string()
        } else {
            format!("{start}-{end}")
        });
    }
    if parts.is_empty() {
        "none".into()
    } else {
        parts.join(",")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn id_ranges() {
        let ids = parse_id_ranges("0-3, 7,9-10").unwrap();
        assert_eq!(
            ids.into_iter().collect::<Vec<_>>(),
            vec![0, 1, 2, 3, 7, 9, 10]
        );
        assert!(parse_id_ranges("3-1").is_err());
        assert!(parse_id_ranges("a").is_err());
        assert!(parse_id_ranges("").is_err());
        assert_eq!(
            format_id_ranges(&parse_id_ranges("0-9,12").unwrap()),
            "0-9,12"
        );
    }

    proptest::proptest! {
        #[test]
        fn ranges_roundtrip(ids in proptest::collection::btree_set(0u64..500, 1..50)) {
            let spec = format_id_ranges(&ids);
            proptest::prop_assert_eq!(parse_id_ranges(&spec).unwrap(), ids);
        }
    }
}
