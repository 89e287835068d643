//! The machine the kernels run on, read once at run time: the CPU as tuned plans are filed
//! under it, and its cache sizes (what the default plans are sized by).

use std::path::Path;
use std::sync::OnceLock;

/// This CPU as the plans see it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Machine {
    /// What tuned plans are filed under: `model name` from /proc/cpuinfo (or the architecture
    /// where there is none), then the core's generation, its vector instructions and the
    /// cache sizes. The name alone does not tell machines apart: a cloud's "AMD EPYC" is a Zen
    /// 1 on one host and a Zen 4 on the next, and the fastest plans differ between them.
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
        // The first processor's fields (every core of the machines tuned for is alike).
        let fields: Vec<(&str, &str)> = cpuinfo
            .lines()
            .map_while(|line| line.split_once(':'))
            .map(|(key, value)| (key.trim(), value.trim()))
            .collect();
        let field = |names: &[&str]| {
            fields
                .iter()
                .find(|(key, value)| names.contains(key) && !value.is_empty())
                .map(|&(_, value)| value)
        };
        let name = field(&["model name", "Processor", "cpu model"])
            .unwrap_or(std::env::consts::ARCH)
            .to_string();
        // x86's family, model and stepping; ARM's implementer, part and revision.
        let generation: Vec<String> = [
            ("family", "cpu family"),
            ("model", "model"),
            ("stepping", "stepping"),
            ("implementer", "CPU implementer"),
            ("part", "CPU part"),
            ("revision", "CPU revision"),
        ]
        .into_iter()
        .filter_map(|(label, key)| field(&[key]).map(|value| format!("{label} {value}")))
        .collect();
        let flags: Vec<&str> = field(&["flags", "Features"])
            .unwrap_or_default()
            .split_whitespace()
            .collect();
        let vectors = if flags.contains(&"avx512f") {
            Some("AVX-512")
        } else if flags.contains(&"avx2") && flags.contains(&"fma") {
            Some("AVX2")
        } else {
            None
        };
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
        let caches = format!(
            "L1d {}, L2 {}, L3 {}",
            in_units(l1d_bytes),
            in_units(l2_bytes),
            in_units(l3_bytes)
        );
        let details: Vec<String> = [generation.join(" ")]
            .into_iter()
            .chain(vectors.map(String::from))
            .chain([caches])
            .filter(|part| !part.is_empty())
            .collect();
        let cpu = format!("{name} ({})", details.join(", "));
        Machine {
            cpu,
            l1d_bytes,
            l2_bytes,
            l3_bytes,
        }
    }
}

/// A cache size as people write it: `48 KiB`, `2 MiB`, `480 MiB`.
fn in_units(bytes: usize) -> String {
    match bytes {
        b if b >= 1 << 20 && b % (1 << 20) == 0 => format!("{} MiB", b >> 20),
        b if b >= 1 << 10 && b % (1 << 10) == 0 => format!("{} KiB", b >> 10),
        b => format!("{b} B"),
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
        let cpuinfo = "processor\t: 0\ncpu family\t: 6\nmodel\t\t: 143\n\
                       model name\t: Intel(R) Xeon(R) Processor\nstepping\t: 8\n\
                       flags\t\t: fpu avx2 fma avx512f\n\n\
                       processor\t: 1\nmodel name\t: another core\n";
        let m = Machine::read(cpuinfo, dir.path());
        assert_eq!(
            m.cpu,
            "Intel(R) Xeon(R) Processor (family 6 model 143 stepping 8, AVX-512, \
             L1d 48 KiB, L2 2 MiB, L3 480 MiB)"
        );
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
        assert_eq!(
            m.cpu,
            format!(
                "{} (L1d 32 KiB, L2 1 MiB, L3 32 MiB)",
                std::env::consts::ARCH
            )
        );
        assert_eq!([m.l1d_bytes, m.l2_bytes, m.l3_bytes], FALLBACK);
        let m = Machine::read("", dir.path());
        assert_eq!([m.l1d_bytes, m.l2_bytes, m.l3_bytes], FALLBACK);
    }

    #[test]
    fn one_name_on_two_generations_files_plans_apart() {
        let dir = tempfile::tempdir().unwrap();
        let epyc = |family: u32, model: u32, flags: &str| {
            Machine::read(
                &format!(
                    "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: {family}\n\
                     model\t\t: {model}\nmodel name\t: AMD EPYC\nstepping\t: 2\n\
                     flags\t\t: fpu {flags}\n"
                ),
                dir.path(),
            )
            .cpu
        };
        let zen1 = epyc(23, 1, "avx2 fma");
        assert!(
            zen1.starts_with("AMD EPYC (family 23 model 1 stepping 2, AVX2,"),
            "{zen1}"
        );
        assert_ne!(zen1, epyc(25, 1, "avx2 fma"));
        // The same core with AVX-512 hidden by its hypervisor runs other kernels.
        assert_ne!(epyc(25, 17, "avx2 fma avx512f"), epyc(25, 17, "avx2 fma"));
        // An ARM core's generation is its implementer, part and revision.
        let arm = Machine::read(
            "processor\t: 0\nFeatures\t: fp asimd\nCPU implementer\t: 0x41\n\
             CPU part\t: 0xd0c\nCPU revision\t: 1\n",
            dir.path(),
        );
        assert!(
            arm.cpu
                .contains("(implementer 0x41 part 0xd0c revision 1, L1d"),
            "{}",
            arm.cpu
        );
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
