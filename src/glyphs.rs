//! The 8 × 8 bitmap font (public-domain `font8x8` glyphs) that the simulated scanner's burnt-in
//! annotations and the figures' rasters are written in: which pixels a line of text sets. No
//! font file, no rasteriser; characters outside ASCII are blank.

/// The pixels `text` sets, (column, row) from its top-left corner, 8 pixels a character.
pub fn text_pixels(text: &str) -> impl Iterator<Item = (usize, usize)> + '_ {
    text.chars().enumerate().flat_map(|(i, c)| {
        let glyph = font8x8::legacy::BASIC_LEGACY
            .get(c as usize)
            .copied()
            .unwrap_or([0; 8]);
        (0..64).filter_map(move |k| {
            let (row, col) = (k / 8, k % 8);
            (glyph[row] >> col & 1 == 1).then_some((8 * i + col, row))
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn characters_advance_eight_pixels_and_a_space_sets_none() {
        let one: Vec<_> = text_pixels("l").collect();
        assert!(!one.is_empty() && one.iter().all(|&(x, y)| x < 8 && y < 8));
        let two: Vec<_> = text_pixels(" l").collect();
        assert_eq!(
            two,
            one.iter().map(|&(x, y)| (x + 8, y)).collect::<Vec<_>>()
        );
        assert_eq!(text_pixels("é").count(), 0);
    }
}
