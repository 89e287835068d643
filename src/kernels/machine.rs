//! The machine the kernels run on, read once at run time: the CPU's name (what tuned plans are
//! filed under) and its cache sizes (what the default plans are sized by).

use std::path::Path;
use std::sync::OnceLock;

/// This CPU as the plans see it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Machine {
    /// `model name` from /proc/cpuinfo, or the architecture where there is none.
    pub cpu: String,
    pub l1d_bytes: usize,
    pub l2_bytes: usize,
    pub l3_bytes: usize,
}

/// What a cache level reads as where sysfs does not say: a common 2020s server core.
const FALLBACK: [usize; 3] = [32 << 10, 1 << 20, 32 << 20];

impl Machine {
    /// This machine, read on first use.
    pub fn current() -> &'static Machine {
        static MACHINE: OnceLock<Machine> = OnceLock::new();
        MACHINE.get_or_init(|| {
            let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
            let caches = Path::new("/sys/devices/system/cpu/cpu0/cache");
            Machine::read(&cpuinfo, caches)
        })
    }

    /// The machine that `cpuinfo` (the text of /proc/cpuinfo) and the cache folder of sysfs
    /// describe; what either leaves out takes [`FALLBACK`]'s value.
    pub fn read(cpuinfo: &str, caches: &Path) -> Machine {
        let cpu = cpuinfo
            .lines()
            .filter_map(|line| line.split_once(':'))
            .find(|(key, _)| matches!(key.trim(), "model name" | "Processor" | "cpu model"))
            .map(|(_, value)| value.trim().to_string())
            .filter(|name| !name.is_empty())
            .unwrap_or_else(|| std::env::consts::ARCH.to_string());
        let mut sizes = [None; 3];
        for index in std::fs::read_dir(caches).into_iter().flatten().flatten() {
            let read = |name: &str| std::fs::read_to_string(index.path().join(name));
            let (Ok(level), Ok(kind), Ok(size)) = (read("level"), read("type"), read("size"))
            else {
                continue;
            };
            let slot = match (level.trim(), kind.trim()) {
                ("1", "Data" | "Unified") => 0,
                ("2", "Data" | "Unified") => 1,
                ("3", "Data" | "Unified") => 2,
                _ => continue,
            };
            if let Some(bytes) = parse_size(size.trim()) {
                sizes[slot] = Some(bytes);
            }
        }
        let [l1d_bytes, l2_bytes, l3_bytes] =
            std::array::from_fn(|i| sizes[i].unwrap_or(FALLBACK[i]));
        Machine {
            cpu,
            l1d_bytes,
            l2_bytes,
            l3_bytes,
        }
    }
}

/// sysfs's cache sizes: `48K`, `2048K`, `32M`, or plain bytes.
fn parse_size(text: &str) -> Option<usize> {
    let (digits, unit) = match text.char_indices().find(|(_, c)| !c.is_ascii_digit()) {
        Some((at, _)) => text.split_at(at),
        None => (text, ""),
    };
    let n: usize = digits.parse().ok()?;
    let scale = match unit {
        "" => 1,
        "K" | "KB" | "KiB" => 1 << 10,
        "M" | "MB" | "MiB" => 1 << 20,
        "G" | "GB" | "GiB" => 1 << 30,
        _ => return None,
    };
    n.checked_mul(scale).filter(|&b| b > 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cache(dir: &Path, index: usize, level: &str, kind: &str, size: &str) {
        let d = dir.join(format!("index{index}"));
        std::fs::create_dir_all(&d).unwrap();
        for (name, text) in [("level", level), ("type", kind), ("size", size)] {
            std::fs::write(d.join(name), format!("{text}\n")).unwrap();
        }
    }

    #[test]
    fn reads_the_name_and_the_data_caches() {
        let dir = tempfile::tempdir().unwrap();
        cache(dir.path(), 0, "1", "Data", "48K");
        cache(dir.path(), 1, "1", "Instruction", "64K");
        cache(dir.path(), 2, "2", "Unified", "2048K");
        cache(dir.path(), 3, "3", "Unified", "480M");
        let cpuinfo = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Processor\nflags\t: fpu\n";
        let m = Machine::read(cpuinfo, dir.path());
        assert_eq!(m.cpu, "Intel(R) Xeon(R) Processor");
        assert_eq!(
            [m.l1d_bytes, m.l2_bytes, m.l3_bytes],
            [48 << 10, 2 << 20, 480 << 20]
        );
    }

    #[test]
    fn what_sysfs_does_not_say_takes_the_fallbacks() {
        let dir = tempfile::tempdir().unwrap();
        cache(dir.path(), 0, "2", "Unified", "a lot");
        cache(dir.path(), 1, "1", "Data", "0K");
        let m = Machine::read("", &dir.path().join("missing"));
        assert_eq!(m.cpu, std::env::consts::ARCH);
        assert_eq!([m.l1d_bytes, m.l2_bytes, m.l3_bytes], FALLBACK);
        let m = Machine::read("", dir.path());
        assert_eq!([m.l1d_bytes, m.l2_bytes, m.l3_bytes], FALLBACK);
    }

    #[test]
    fn sizes_parse_in_sysfs_units() {
        assert_eq!(parse_size("48K"), Some(48 << 10));
        assert_eq!(parse_size("32M"), Some(32 << 20));
        assert_eq!(parse_size("4096"), Some(4096));
        assert_eq!(parse_size("K"), None);
        assert_eq!(parse_size("12Q"), None);
        assert_eq!(parse_size("99999999999999999999G"), None);
    }
}
