//! What kind of image a byte string is, by its magic bytes, and which kinds panoloc decodes.
//!
//! Phones send JPEG, WebP (Android's camera and share sheets) and HEIC (the iPhone default). One
//! sniffer serves the upload reader (the stored file's extension, a 415 for what cannot be
//! decoded) and the decoder (a HEIC file gets an answer that says what to do, not "unknown
//! format"), so the two never disagree about a file.

/// An image container panoloc recognises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageKind {
    Jpeg,
    Png,
    Webp,
    /// HEIF: HEIC (HEVC stills), AVIF and other ISO-BMFF image brands. Recognised, not decoded.
    Heif,
}

/// Why a HEIF file is refused, and what to do about it. Decoding HEIC needs libheif: the
/// maintained `libheif-rs` needs libheif 1.17 or newer and Debian 12 ships 1.15, and building
/// libheif from source (with its HEVC decoder) into every build was judged not worth it yet.
pub const HEIF_UNSUPPORTED: &str = "HEIC/HEIF photos (the iPhone camera's default) cannot be decoded by this build; \
     send a JPEG, PNG or WebP instead: convert it (`heif-convert photo.heic photo.jpg`, from Debian's \
     libheif-examples) or set the iPhone's Camera > Formats to Most Compatible";

/// ISO-BMFF brands of HEIF still images (HEIC, HEVC sequences, the generic `mif1`/`msf1`, AVIF).
const HEIF_BRANDS: [&[u8; 4]; 9] = [b"heic", b"heix", b"heim", b"heis", b"hevc", b"hevx", b"mif1", b"msf1", b"avif"];

impl ImageKind {
    /// The kind of `bytes`, from their first bytes; None for anything else.
    pub fn sniff(bytes: &[u8]) -> Option<Self> {
        if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            Some(Self::Jpeg)
        } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
            Some(Self::Png)
        } else if bytes.len() >= 12 && &bytes[..4] == b"RIFF" && &bytes[8..12] == b"WEBP" {
            Some(Self::Webp)
        } else if bytes.len() >= 12 && &bytes[4..8] == b"ftyp" && HEIF_BRANDS.iter().any(|b| &bytes[8..12] == *b) {
            Some(Self::Heif)
        } else {
            None
        }
    }

    /// The kind a declared media type (`image/webp`...) names.
    pub fn from_media_type(media_type: &str) -> Option<Self> {
        match media_type {
            "image/jpeg" | "image/jpg" => Some(Self::Jpeg),
            "image/png" => Some(Self::Png),
            "image/webp" => Some(Self::Webp),
            "image/heic" | "image/heif" | "image/heic-sequence" | "image/heif-sequence" | "image/avif" => {
                Some(Self::Heif)
            }
            _ => None,
        }
    }

    /// Whether panoloc can decode it.
    pub fn decodable(self) -> bool {
        !matches!(self, Self::Heif)
    }

    /// The file extension an image of this kind is stored under.
    pub fn extension(self) -> &'static str {
        match self {
            Self::Jpeg => "jpg",
            Self::Png => "png",
            Self::Webp => "webp",
            Self::Heif => "heic",
        }
    }
}

/// File extensions of the images an input folder is scanned for (lowercase): what decodes, and
/// HEIC, so a folder of iPhone photos is reported file by file rather than silently found empty.
pub const FOLDER_EXTENSIONS: [&str; 6] = ["jpg", "jpeg", "png", "webp", "heic", "heif"];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn magic_bytes_name_the_kind() {
        assert_eq!(ImageKind::sniff(&[0xFF, 0xD8, 0xFF, 0xE0]), Some(ImageKind::Jpeg));
        assert_eq!(ImageKind::sniff(b"\x89PNG\r\n\x1a\n...."), Some(ImageKind::Png));
        assert_eq!(ImageKind::sniff(b"RIFF\x10\0\0\0WEBPVP8L"), Some(ImageKind::Webp));
        assert_eq!(ImageKind::sniff(b"\0\0\0\x18ftypheic\0\0\0\0"), Some(ImageKind::Heif));
        assert_eq!(ImageKind::sniff(b"\0\0\0\x18ftypmp42\0\0\0\0"), None, "an MP4 video is no image");
        assert_eq!(ImageKind::sniff(b"GIF89a"), None);
        assert_eq!(ImageKind::from_media_type("image/heic"), Some(ImageKind::Heif));
        assert!(!ImageKind::Heif.decodable() && ImageKind::Webp.decodable());
    }
}
