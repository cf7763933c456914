//! NGSIM sites and their 15-minute windows, and window selection by name or time range.
//!
//! A window's rows share one *origin*: `Global_Time − 100 ms × Frame_ID` is constant within a
//! window (frames restart in each window), so rows are grouped into windows by that origin and
//! a named window is the group whose origin lies near the window's nominal start. This stays
//! right where consecutive windows overlap in clock time (the export file has such overlaps).

use serde::{Deserialize, Serialize};

use crate::{Error, Result, units};

/// An NGSIM study site.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Location {
    /// US Highway 101 (Hollywood Freeway), Los Angeles, 2005-06-15.
    #[serde(rename = "us-101")]
    Us101,
    /// Interstate 80, Emeryville, 2005-04-13.
    #[serde(rename = "i-80")]
    I80,
    /// Lankershim Boulevard, Los Angeles (arterial), 2005-06-16.
    #[serde(rename = "lankershim")]
    Lankershim,
    /// Peachtree Street, Atlanta (arterial), 2006-11-08.
    #[serde(rename = "peachtree")]
    Peachtree,
}

/// Tolerance between a window's origin and its nominal start (NGSIM origins lie within a
/// minute of it).
const ORIGIN_TOLERANCE_MS: i64 = 3 * 60 * 1000;

impl Location {
    /// Every site, in the order of the export file's documentation.
    pub const ALL: [Location; 4] =
        [Location::Us101, Location::I80, Location::Lankershim, Location::Peachtree];

    /// The name used in the export file's `Location` column and in window names.
    pub fn name(self) -> &'static str {
        match self {
            Location::Us101 => "us-101",
            Location::I80 => "i-80",
            Location::Lankershim => "lankershim",
            Location::Peachtree => "peachtree",
        }
    }

    /// Parses a site name (`us-101`, `us101`, `i-80`, `i80`, …), case-insensitively.
    pub fn parse(s: &str) -> Option<Location> {
        match s.trim().to_ascii_lowercase().replace(['-', '_'], "").as_str() {
            "us101" => Some(Location::Us101),
            "i80" => Some(Location::I80),
            "lankershim" => Some(Location::Lankershim),
            "peachtree" => Some(Location::Peachtree),
            _ => None,
        }
    }

    /// Parses the export file's `Location` value; the exact lower-case names take a fast path
    /// (this runs once per row).
    #[inline]
    pub fn from_bytes(raw: &[u8]) -> Option<Location> {
        match raw {
            b"us-101" => Some(Location::Us101),
            b"i-80" => Some(Location::I80),
            b"lankershim" => Some(Location::Lankershim),
            b"peachtree" => Some(Location::Peachtree),
            _ => std::str::from_utf8(raw).ok().and_then(Location::parse),
        }
    }

    /// Epoch milliseconds of local midnight on the recording day.
    pub fn local_midnight_ms(self) -> i64 {
        1000 * match self {
            Location::Us101 => 1_118_818_800,      // 2005-06-15 00:00 PDT
            Location::I80 => 1_113_375_600,        // 2005-04-13 00:00 PDT
            Location::Lankershim => 1_118_905_200, // 2005-06-16 00:00 PDT
            Location::Peachtree => 1_162_962_000,  // 2006-11-08 00:00 EST
        }
    }

    /// The standard 15-minute windows as (start, end) minutes after local midnight
    /// (US-101 07:50, 08:05, 08:20; I-80 16:00, 17:00, 17:15; each 15 minutes).
    pub fn windows(self) -> &'static [(u32, u32)] {
        match self {
            Location::Us101 => &[(470, 485), (485, 500), (500, 515)],
            Location::I80 => &[(960, 975), (1020, 1035), (1035, 1050)],
            Location::Lankershim => &[(510, 525), (525, 540)],
            Location::Peachtree => &[(765, 780), (960, 975)],
        }
    }

    /// Lanes that count as road for the off-road test (`x ≥ lanes × lane width`): US-101 has
    /// five main lanes and an auxiliary lane; I-80 six lanes (lane 1 is the HOV lane).
    pub fn road_lanes(self) -> u32 {
        match self {
            Location::Us101 => 6,
            Location::I80 => 6,
            Location::Lankershim => 4,
            Location::Peachtree => 3,
        }
    }

    /// Approximate length of the study section in metres (US-101 2,100 ft; I-80 1,650 ft).
    pub fn section_length_m(self) -> f64 {
        units::ft_to_m(match self {
            Location::Us101 => 2100.0,
            Location::I80 => 1650.0,
            Location::Lankershim => 1600.0,
            Location::Peachtree => 2100.0,
        })
    }

    /// Guesses the site from a research-release file name: US-101 files are named after their
    /// morning windows (`trajectories-0750am-0805am.txt`), I-80 after afternoon ones.
    pub fn from_file_name(name: &str) -> Option<Location> {
        let lower = name.to_ascii_lowercase();
        for loc in Location::ALL {
            if lower.contains(loc.name()) || lower.contains(&loc.name().replace('-', "")) {
                return Some(loc);
            }
        }
        for (loc, tags) in [
            (Location::Us101, ["0750am", "0805am", "0820am"]),
            (Location::I80, ["0400pm", "0500pm", "0515pm"]),
        ] {
            if tags.iter().any(|t| lower.contains(&format!("trajectories-{t}"))) {
                return Some(loc);
            }
        }
        None
    }
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Formats minutes after midnight as `HHMM`.
fn hhmm(minutes: u32) -> String {
    format!("{:02}{:02}", minutes / 60, minutes % 60)
}

/// A selection of rows: a site, and optionally a window of it or a clock-time range.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WindowSpec {
    /// The site; rows of other sites are not selected.
    pub location: Location,
    /// What to select at that site.
    pub select: WindowSelect,
}

/// What part of a site's recording a [`WindowSpec`] selects.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum WindowSelect {
    /// Every window of the site.
    All,
    /// One standard 15-minute window, by its nominal (start, end) in minutes after midnight.
    Named(u32, u32),
    /// Rows with `Global_Time` in `[start_ms, end_ms)`, epoch milliseconds.
    Range {
        /// First selected epoch millisecond.
        start_ms: i64,
        /// First epoch millisecond after the range.
        end_ms: i64,
    },
}

impl WindowSpec {
    /// Parses `us-101`, `us-101:0750-0805` (a standard window), `i-80:1605-1610` (a clock range
    /// on the recording day, local time) or `us-101:ms:START-END` (epoch milliseconds).
    pub fn parse(spec: &str) -> Result<WindowSpec> {
        let err = |message: &str| Error::Window { spec: spec.to_string(), message: message.into() };
        let (loc, rest) = match spec.split_once(':') {
            Some((l, r)) => (l, Some(r)),
            None => (spec, None),
        };
        let location = Location::parse(loc).ok_or_else(|| {
            err("unknown site; expected us-101, i-80, lankershim or peachtree before ':'")
        })?;
        let Some(rest) = rest else {
            return Ok(WindowSpec { location, select: WindowSelect::All });
        };
        if let Some(ms) = rest.strip_prefix("ms:") {
            let (a, b) = ms.split_once('-').ok_or_else(|| err("expected ms:START-END"))?;
            let start_ms = a.trim().parse().map_err(|_| err("START is not an integer"))?;
            let end_ms = b.trim().parse().map_err(|_| err("END is not an integer"))?;
            if end_ms <= start_ms {
                return Err(err("END must be after START"));
            }
            return Ok(WindowSpec { location, select: WindowSelect::Range { start_ms, end_ms } });
        }
        let (a, b) = rest.split_once('-').ok_or_else(|| err("expected HHMM-HHMM after ':'"))?;
        let parse_hm = |s: &str| -> Result<u32> {
            let s = s.trim().trim_end_matches(|c: char| c.is_ascii_alphabetic());
            let digits: String = s.chars().filter(|c| *c != ':').collect();
            if digits.len() != 4 || !digits.chars().all(|c| c.is_ascii_digit()) {
                return Err(err("times must be HHMM (e.g. 0750) or HH:MM"));
            }
            let h: u32 = digits[..2].parse().map_err(|_| err("bad hour"))?;
            let m: u32 = digits[2..].parse().map_err(|_| err("bad minute"))?;
            if h > 23 || m > 59 {
                return Err(err("time of day out of range"));
            }
            Ok(h * 60 + m)
        };
        let (start, end) = (parse_hm(a)?, parse_hm(b)?);
        if end <= start {
            return Err(err("the end time must be after the start time"));
        }
        if location.windows().contains(&(start, end)) {
            return Ok(WindowSpec { location, select: WindowSelect::Named(start, end) });
        }
        let midnight = location.local_midnight_ms();
        Ok(WindowSpec {
            location,
            select: WindowSelect::Range {
                start_ms: midnight + i64::from(start) * 60_000,
                end_ms: midnight + i64::from(end) * 60_000,
            },
        })
    }

    /// Whether a row of `location` at epoch time `time_ms` with window origin `origin_ms` is
    /// selected.
    #[inline]
    pub fn selects(&self, location: Location, time_ms: i64, origin_ms: i64) -> bool {
        if location != self.location {
            return false;
        }
        match self.select {
            WindowSelect::All => true,
            WindowSelect::Named(start, _) => {
                let nominal = self.location.local_midnight_ms() + i64::from(start) * 60_000;
                (origin_ms - nominal).abs() <= ORIGIN_TOLERANCE_MS
            }
            WindowSelect::Range { start_ms, end_ms } => time_ms >= start_ms && time_ms < end_ms,
        }
    }
}

impl std::fmt::Display for WindowSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.select {
            WindowSelect::All => write!(f, "{}", self.location),
            WindowSelect::Named(a, b) => write!(f, "{}:{}-{}", self.location, hhmm(a), hhmm(b)),
            WindowSelect::Range { start_ms, end_ms } => {
                write!(f, "{}:ms:{start_ms}-{end_ms}", self.location)
            }
        }
    }
}

/// The name of the window whose rows have origin `origin_ms`: the standard window it belongs
/// to (`us-101:0750-0805`), or `site@HHMM` for an origin far from every standard start.
pub fn window_name(location: Location, origin_ms: i64) -> String {
    let midnight = location.local_midnight_ms();
    for &(start, end) in location.windows() {
        let nominal = midnight + i64::from(start) * 60_000;
        if (origin_ms - nominal).abs() <= ORIGIN_TOLERANCE_MS {
            return format!("{location}:{}-{}", hhmm(start), hhmm(end));
        }
    }
    let minutes = ((origin_ms - midnight).max(0) / 60_000) as u32;
    format!("{location}@{}", hhmm(minutes))
}

/// Epoch milliseconds of a standard window's nominal start.
pub fn nominal_start_ms(location: Location, start_minutes: u32) -> i64 {
    location.local_midnight_ms() + i64::from(start_minutes) * 60_000
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_named_windows_and_ranges() {
        let w = WindowSpec::parse("us-101:0750-0805").unwrap();
        assert_eq!(w.select, WindowSelect::Named(470, 485));
        assert_eq!(w.to_string(), "us-101:0750-0805");
        let w = WindowSpec::parse("I80:16:05-16:10").unwrap();
        assert_eq!(w.location, Location::I80);
        assert!(matches!(w.select, WindowSelect::Range { .. }));
        assert_eq!(WindowSpec::parse("i-80").unwrap().select, WindowSelect::All);
        let w = WindowSpec::parse("us-101:ms:10-20").unwrap();
        assert!(w.selects(Location::Us101, 10, 0) && !w.selects(Location::Us101, 20, 0));
    }

    #[test]
    fn rejects_bad_specs_with_a_reason() {
        for bad in ["mars:0750-0805", "us-101:0750", "us-101:2599-2600", "us-101:0805-0750"] {
            let e = WindowSpec::parse(bad).unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
    }

    #[test]
    fn names_the_window_of_the_real_excerpt_origin() {
        // Origin of the shipped US-101 excerpt: 14:49:38.9 UTC = 07:49:38.9 PDT.
        assert_eq!(window_name(Location::Us101, 1_118_846_978_900), "us-101:0750-0805");
        let w = WindowSpec::parse("us-101:0750-0805").unwrap();
        assert!(w.selects(Location::Us101, 0, 1_118_846_978_900));
        assert!(!WindowSpec::parse("us-101:0805-0820").unwrap().selects(
            Location::Us101,
            0,
            1_118_846_978_900
        ));
    }
}
