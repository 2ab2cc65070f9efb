//! PostgreSQL's binary COPY format for the `windows` table, so a panorama's windows (or a whole
//! gallery's) go in as one stream rather than one INSERT each.

use crate::windows::Window;

/// `COPY ... FROM STDIN` statement matching [`WindowRows`].
pub const COPY_WINDOWS: &str =
    "COPY windows (panorama_id, window_index, yaw_deg, fov_deg, embedding) FROM STDIN (FORMAT BINARY)";

/// A binary COPY stream of window rows: header, tuples, trailer.
pub struct WindowRows {
    buf: Vec<u8>,
}

impl Default for WindowRows {
    fn default() -> Self {
        let mut buf = Vec::with_capacity(1 << 16);
        buf.extend_from_slice(b"PGCOPY\n\xff\r\n\0");
        buf.extend_from_slice(&0i32.to_be_bytes()); // flags
        buf.extend_from_slice(&0i32.to_be_bytes()); // header extension length
        Self { buf }
    }
}

impl WindowRows {
    /// One row; `descriptor` becomes a pgvector `vector` (its binary form: dims, unused, floats).
    pub fn push(&mut self, panorama_id: i64, window: &Window, descriptor: &[f32]) -> anyhow::Result<()> {
        let dims = i16::try_from(descriptor.len())
            .map_err(|_| anyhow::anyhow!("{} dims exceed pgvector's 16,000", descriptor.len()))?;
        let b = &mut self.buf;
        b.extend_from_slice(&5i16.to_be_bytes());
        b.extend_from_slice(&8i32.to_be_bytes());
        b.extend_from_slice(&panorama_id.to_be_bytes());
        b.extend_from_slice(&4i32.to_be_bytes());
        b.extend_from_slice(&(window.index as i32).to_be_bytes());
        b.extend_from_slice(&8i32.to_be_bytes());
        b.extend_from_slice(&window.yaw_deg.to_be_bytes());
        b.extend_from_slice(&8i32.to_be_bytes());
        b.extend_from_slice(&window.fov_deg.to_be_bytes());
        b.extend_from_slice(&(4 + 4 * descriptor.len() as i32).to_be_bytes());
        b.extend_from_slice(&dims.to_be_bytes());
        b.extend_from_slice(&0i16.to_be_bytes());
        for v in descriptor {
            b.extend_from_slice(&v.to_be_bytes());
        }
        Ok(())
    }

    /// The finished stream.
    pub fn finish(mut self) -> Vec<u8> {
        self.buf.extend_from_slice(&(-1i16).to_be_bytes());
        self.buf
    }
}
