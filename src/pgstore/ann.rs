//! Which pgvector index serves a gallery's candidates, chosen by the descriptor length.
//!
//! pgvector's HNSW indexes `vector` up to 2,000 dimensions and `halfvec` up to 4,000; the default
//! encoder's VLAD descriptor has 12,288. So: `vector` with `vector_ip_ops` up to 2,000, `halfvec`
//! (an expression index; the column keeps full precision for the exact re-score) up to 4,000, and
//! beyond that an HNSW index over the sign bits (`binary_quantize`, Hamming distance, indexable up
//! to 64,000 bits) whose shortlist is re-ranked by the exact inner product. Every candidate
//! panorama is then re-scored exactly by search, so the index only has to find the panoramas.

/// The index kind for one descriptor length.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AnnIndex {
    /// HNSW over the vectors themselves (`vector_ip_ops`).
    Vector,
    /// HNSW over half-precision copies (`halfvec_ip_ops`).
    HalfVector,
    /// HNSW over the sign bits (`bit_hamming_ops`), with an exact re-rank of its shortlist.
    SignBits,
}

/// pgvector's HNSW limits, by column type.
const VECTOR_MAX_DIM: usize = 2_000;
const HALFVEC_MAX_DIM: usize = 4_000;
/// How many windows the sign-bit index shortlists per window asked, before the exact re-rank.
pub const SIGN_BITS_SHORTLIST: usize = 4;
/// pgvector's largest `hnsw.ef_search`.
pub const MAX_EF_SEARCH: usize = 1_000;

impl AnnIndex {
    pub fn for_dim(dim: usize) -> Self {
        if dim <= VECTOR_MAX_DIM {
            Self::Vector
        } else if dim <= HALFVEC_MAX_DIM {
            Self::HalfVector
        } else {
            Self::SignBits
        }
    }

    /// The index over `windows`, made once the first descriptor fixes `dim`.
    pub fn create_sql(self, dim: usize) -> String {
        let expression = match self {
            Self::Vector => format!("(embedding::vector({dim})) vector_ip_ops"),
            Self::HalfVector => format!("(embedding::halfvec({dim})) halfvec_ip_ops"),
            Self::SignBits => format!("(binary_quantize(embedding)::bit({dim})) bit_hamming_ops"),
        };
        format!(
            "CREATE INDEX IF NOT EXISTS windows_ann ON windows USING hnsw ({expression}) WITH (m = 16, ef_construction = 64)"
        )
    }

    /// The owners of the `$2` windows nearest to the query `$1` (a `real[]`), in the index's order;
    /// the sign-bit index takes a shortlist of `$3` first.
    pub fn candidates_sql(self, dim: usize) -> String {
        match self {
            Self::Vector => format!(
                "SELECT panorama_id FROM windows ORDER BY embedding::vector({dim}) <#> $1::real[]::vector({dim}) LIMIT $2"
            ),
            Self::HalfVector => format!(
                "SELECT panorama_id FROM windows ORDER BY embedding::halfvec({dim}) <#> $1::real[]::halfvec({dim}) LIMIT $2"
            ),
            Self::SignBits => format!(
                "SELECT panorama_id FROM (SELECT panorama_id, embedding FROM windows \
                 ORDER BY binary_quantize(embedding)::bit({dim}) <~> binary_quantize($1::real[]::vector({dim})) LIMIT $3) \
                 AS shortlist ORDER BY embedding <#> $1::real[]::vector LIMIT $2"
            ),
        }
    }

    /// The rows the index scan must yield for `k` windows at the caller's `ef`: `k`, or for the
    /// sign bits a shortlist of at least `k` x [`SIGN_BITS_SHORTLIST`] and at least `ef` (so that
    /// `--ef` lengthens it, as it widens the other indexes' search).
    pub fn scanned_rows(self, k: usize, ef: usize) -> usize {
        match self {
            Self::SignBits => (k * SIGN_BITS_SHORTLIST).max(ef),
            _ => k,
        }
    }

    /// The HNSW breadth for `k` windows at the caller's `ef`: at least the rows the scan must
    /// yield, up to pgvector's largest (its iterative scan goes on past it to fill the LIMIT).
    pub fn ef_search(self, k: usize, ef: usize) -> usize {
        ef.max(self.scanned_rows(k, ef)).clamp(1, MAX_EF_SEARCH)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_index_follows_pgvector_limits() {
        assert_eq!(AnnIndex::for_dim(256), AnnIndex::Vector);
        assert_eq!(AnnIndex::for_dim(2_000), AnnIndex::Vector);
        assert_eq!(AnnIndex::for_dim(3_072), AnnIndex::HalfVector);
        assert_eq!(AnnIndex::for_dim(12_288), AnnIndex::SignBits);
        assert_eq!(AnnIndex::SignBits.ef_search(100, 40), 400);
        assert_eq!((AnnIndex::SignBits.scanned_rows(100, 40), AnnIndex::SignBits.scanned_rows(100, 1600)), (400, 1600));
        assert_eq!(AnnIndex::SignBits.ef_search(100, 1600), MAX_EF_SEARCH);
        assert_eq!(AnnIndex::Vector.scanned_rows(100, 1600), 100);
        assert_eq!(AnnIndex::Vector.ef_search(100, 400), 400);
        assert_eq!(AnnIndex::Vector.ef_search(5_000, 400), MAX_EF_SEARCH);
    }
}
