// MediaPipe face-mesh landmark indices used by Mouthpiece (same numbering as the markerless tracker).
// Subject's left = +x in the canonical mesh (291 is the subject's left mouth corner).

/** MPEG-4 feature point -> MediaPipe landmark index. */
export const FEATURE_POINT_LANDMARK: Readonly<Record<string, number>> = Object.freeze({
  '2.1': 152, // bottom of the chin
  '2.2': 13, // middle of the upper inner lip
  '2.3': 14, // middle of the lower inner lip
  '2.4': 308, // left inner lip corner
  '2.5': 78, // right inner lip corner
  '8.1': 0, // middle of the upper outer lip
  '8.2': 17, // middle of the lower outer lip
  '8.3': 291, // left outer lip corner
  '8.4': 61, // right outer lip corner
  '8.5': 269, // upper outer lip, between left corner and middle
  '8.6': 39, // upper outer lip, between right corner and middle
  '8.7': 405, // lower outer lip, between left corner and middle
  '8.8': 181, // lower outer lip, between right corner and middle
  '9.1': 98, // right nostril (alar base) — defines the nostrils' line for MNS0 with 9.2
  '9.2': 327, // left nostril (alar base)
  '9.3': 4, // nose tip
  '9.15': 2, // bottom middle of the nose (subnasale)
});

/** Inner contour of the upper lip, right corner to left corner (corners excluded). */
export const UPPER_INNER_LIP = [191, 80, 81, 82, 13, 312, 311, 310, 415] as const;
/** Inner contour of the lower lip, right corner to left corner (corners excluded). */
export const LOWER_INNER_LIP = [95, 88, 178, 87, 14, 317, 402, 318, 324] as const;
/** Inner lip corners (right, left). */
export const INNER_LIP_CORNERS = [78, 308] as const;
/** Outer lip contour, upper part, right corner to left corner. */
export const UPPER_OUTER_LIP = [61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291] as const;
/** Outer lip contour, lower part, right corner to left corner. */
export const LOWER_OUTER_LIP = [61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291] as const;

/** Eye openings (lid contours), subject's right eye then left eye. */
export const RIGHT_EYE_CONTOUR = [33, 7, 163, 144, 145, 153, 154, 155, 133, 173, 157, 158, 159, 160, 161, 246] as const;
export const LEFT_EYE_CONTOUR = [263, 249, 390, 373, 374, 380, 381, 382, 362, 398, 384, 385, 386, 387, 388, 466] as const;

/** Landmarks of the forehead, eyes and nose bridge: never moved by any lip/jaw FAP. */
export const RIGID_LANDMARKS = [10, 151, 9, 8, 168, 6, 33, 133, 263, 362, 159, 145, 386, 374] as const;

export function landmarkOf(featurePoint: string): number {
  const index = FEATURE_POINT_LANDMARK[featurePoint];
  if (index === undefined) throw new Error(`feature point ${featurePoint} is not defined on the face mesh`);
  return index;
}
