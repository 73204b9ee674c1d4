//! `<dataset>.tar.zst`: one archive per dataset for plain downloads, written so the same
//! files give the same bytes (ustar, entries in the order given, mtime 0, owner 0, mode 0644,
//! zstd level 3 on one thread) and read back by `verify`. GNU tar, bsdtar and Python's
//! tarfile read it (`tar --zstd -xf` or `zstd -dc | tar -x`). Written here instead of taking
//! a tar crate: regular files are all a release holds, which is a few dozen lines.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};

const BLOCK: usize = 512;
/// zstd's default level: parts are already zstd-compressed Parquet, so higher levels only cost time.
const ZSTD_LEVEL: i32 = 3;

/// Writes `entries` (name inside the archive, file on disk) as a zstd-compressed tar.
pub fn write_tar_zst(out: &Path, entries: &[(String, PathBuf)]) -> Result<()> {
    let file = File::create(out).with_context(|| format!("creating {}", out.display()))?;
    let mut zst = zstd::stream::write::Encoder::new(BufWriter::new(file), ZSTD_LEVEL)?;
    zst.include_checksum(true)?;
    for (name, path) in entries {
        let mut src = File::open(path).with_context(|| format!("opening {}", path.display()))?;
        let size = src.metadata()?.len();
        zst.write_all(&header(name, size)?)?;
        let copied = std::io::copy(&mut src, &mut zst).with_context(|| format!("archiving {}", path.display()))?;
        if copied != size {
            bail!("{} changed size while being archived", path.display());
        }
        zst.write_all(&vec![0u8; padding(size)])?;
    }
    // The end of an archive: two zero blocks.
    zst.write_all(&[0u8; 2 * BLOCK])?;
    let mut w = zst.finish()?;
    w.flush()?;
    w.into_inner().map_err(|e| e.into_error())?.sync_all().with_context(|| format!("syncing {}", out.display()))?;
    Ok(())
}

fn padding(size: u64) -> usize {
    (BLOCK - (size % BLOCK as u64) as usize) % BLOCK
}

/// Writes `value` as a NUL-terminated octal number filling `field`.
fn octal(field: &mut [u8], value: u64) {
    let digits = field.len() - 1;
    let s = format!("{value:0digits$o}");
    field[..digits].copy_from_slice(s.as_bytes());
    field[digits] = 0;
}

/// A ustar header of a regular file. Names over 100 bytes are split into prefix and name at a
/// `/`; sizes of 8 GiB and over use the base-256 form GNU tar and others read.
fn header(name: &str, size: u64) -> Result<[u8; BLOCK]> {
    let mut h = [0u8; BLOCK];
    let (prefix, base) = if name.len() <= 100 {
        ("", name)
    } else {
        match name.char_indices().filter(|&(i, c)| c == '/' && i <= 155 && name.len() - i - 1 <= 100).next_back() {
            Some((i, _)) => (&name[..i], &name[i + 1..]),
            None => bail!("{name}: too long a path for a tar archive"),
        }
    };
    h[..base.len()].copy_from_slice(base.as_bytes());
    octal(&mut h[100..108], 0o644);
    octal(&mut h[108..116], 0);
    octal(&mut h[116..124], 0);
    if size < 1 << 33 {
        octal(&mut h[124..136], size);
    } else {
        h[124] = 0x80;
        h[128..136].copy_from_slice(&size.to_be_bytes());
    }
    octal(&mut h[136..148], 0);
    h[156] = b'0';
    h[257..263].copy_from_slice(b"ustar\0");
    h[263..265].copy_from_slice(b"00");
    h[345..345 + prefix.len()].copy_from_slice(prefix.as_bytes());
    // The checksum is the byte sum with its own field read as spaces.
    h[148..156].fill(b' ');
    let sum: u32 = h.iter().map(|&b| b as u32).sum();
    let s = format!("{sum:06o}\0 ");
    h[148..156].copy_from_slice(s.as_bytes());
    Ok(h)
}

/// One member of an archive, as read back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Member {
    pub name: String,
    pub bytes: u64,
    pub sha256: String,
}

fn field_str(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).to_string()
}

fn parse_octal(b: &[u8]) -> Option<u64> {
    if b[0] & 0x80 != 0 {
        return Some(b[b.len() - 8..].iter().fold(0u64, |v, &c| (v << 8) | c as u64));
    }
    let s = field_str(b);
    let s = s.trim_matches(|c: char| c == ' ' || c == '\0');
    if s.is_empty() {
        return Some(0);
    }
    u64::from_str_radix(s, 8).ok()
}

/// The members of a `.tar.zst` with the sha256 of each, checking every header's checksum.
pub fn read_tar_zst(path: &Path) -> Result<Vec<Member>> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut r = zstd::stream::read::Decoder::new(BufReader::new(file))
        .with_context(|| format!("{}: not a zstd stream", path.display()))?;
    let mut members = Vec::new();
    let mut h = [0u8; BLOCK];
    let mut buf = vec![0u8; 1 << 20];
    loop {
        r.read_exact(&mut h).with_context(|| format!("{}: the archive ends early", path.display()))?;
        if h.iter().all(|&b| b == 0) {
            return Ok(members);
        }
        let recorded = parse_octal(&h[148..156]);
        let mut copy = h;
        copy[148..156].fill(b' ');
        let sum: u64 = copy.iter().map(|&b| b as u64).sum();
        if recorded != Some(sum) {
            bail!("{}: a damaged tar header after {} members", path.display(), members.len());
        }
        let (prefix, base) = (field_str(&h[345..500]), field_str(&h[..100]));
        let name = if prefix.is_empty() { base } else { format!("{prefix}/{base}") };
        let size = parse_octal(&h[124..136])
            .with_context(|| format!("{}: member {name} has an unreadable size", path.display()))?;
        if h[156] != b'0' && h[156] != 0 {
            bail!("{}: member {name} is not a regular file", path.display());
        }
        let mut hasher = Sha256::new();
        let mut left = size;
        while left > 0 {
            let n = left.min(buf.len() as u64) as usize;
            r.read_exact(&mut buf[..n]).with_context(|| format!("{}: member {name} is cut short", path.display()))?;
            hasher.update(&buf[..n]);
            left -= n as u64;
        }
        let mut pad = vec![0u8; padding(size)];
        r.read_exact(&mut pad).with_context(|| format!("{}: member {name} is cut short", path.display()))?;
        members.push(Member { name, bytes: size, sha256: hex::encode(hasher.finalize()) });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn members_read_back_with_their_hashes() {
        let dir = tempfile::tempdir().unwrap();
        let long = format!("{}/{}", "d".repeat(80), "f".repeat(60));
        let files = [("a/one.bin", vec![7u8; 513]), ("a/empty", vec![]), (long.as_str(), b"x".to_vec())];
        let mut entries = Vec::new();
        for (i, (name, bytes)) in files.iter().enumerate() {
            let p = dir.path().join(format!("f{i}"));
            std::fs::write(&p, bytes).unwrap();
            entries.push((name.to_string(), p));
        }
        let out = dir.path().join("x.tar.zst");
        write_tar_zst(&out, &entries).unwrap();
        let first = std::fs::read(&out).unwrap();
        let members = read_tar_zst(&out).unwrap();
        assert_eq!(members.len(), 3);
        for (m, (name, bytes)) in members.iter().zip(&files) {
            assert_eq!(m.name, *name);
            assert_eq!(m.bytes, bytes.len() as u64);
            assert_eq!(m.sha256, hex::encode(Sha256::digest(bytes)));
        }
        // Same files, same bytes.
        write_tar_zst(&out, &entries).unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), first);
    }

    #[test]
    fn a_damaged_header_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f");
        std::fs::write(&p, b"hello").unwrap();
        let mut h = header("f", 5).unwrap();
        h[0] = b'g';
        let mut tar = h.to_vec();
        tar.extend_from_slice(b"hello");
        tar.resize(2 * BLOCK + 2 * BLOCK, 0);
        let out = dir.path().join("bad.tar.zst");
        std::fs::write(&out, zstd::encode_all(&tar[..], 3).unwrap()).unwrap();
        let err = read_tar_zst(&out).unwrap_err().to_string();
        assert!(err.contains("damaged tar header"), "{err}");
    }
}
