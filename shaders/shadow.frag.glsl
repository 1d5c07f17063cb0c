#version 330 core
// How much a point of the ground is covered, by how close the surface above it comes: strong
// where a foot touches, faint under the body (blended with MAX).
in float v_height;
out vec4 f_occ;
void main() {
    float h = max(v_height, 0.0);
    f_occ = vec4(max(exp(-h / 0.06), 0.55 * exp(-h / 0.7)), 0.0, 0.0, 1.0);
}
